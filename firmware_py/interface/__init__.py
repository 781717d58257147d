"""The vehicle/autopilot contract, shared by the flight software, the simulator and the ground station.

Messages (:mod:`.messages`), geodesy, the airframe schema and its TOML files, the Table 1
conditions, ids and ports (:mod:`.ids`), the HIL codec and its float32 quantisation
(:mod:`.hil_codec`, :mod:`.wire`), MAVLink framing (:mod:`.framing`), the UDP transport
(:mod:`.transport`), the programs' command-line and process helpers (:mod:`.process`), and the
flight logs' ULog format and topics (:mod:`.ulog`, :mod:`.ulog_topics`).
Nothing here imports the plant, the autopilot or the ground station (docs/architecture.md).
Import the modules themselves; this package imports nothing.
"""
