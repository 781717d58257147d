"""Where a ground-station session's UDP socket lives: :class:`Endpoint` and :func:`parse_endpoint`."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Endpoint", "parse_endpoint"]


@dataclass(frozen=True)
class Endpoint:
    """Where the session's socket lives.

    Attributes
    ----------
    mode : {"in", "out"}
        ``in``: bind ``host:port`` and answer whoever sends (the vehicle sends first, as
        to QGroundControl and MAVSDK); ``out``: bind any port and send to ``host:port``.
    host : str
    port : int
    """

    mode: str
    host: str
    port: int

    def __str__(self) -> str:
        return f"udp{self.mode}:{self.host}:{self.port}"


def parse_endpoint(text: str | int) -> Endpoint:
    """An :class:`Endpoint` from ``udpin:HOST:PORT``, ``udpin://HOST:PORT``, ``udpout:…``,
    ``udp:…`` (= udpin), ``HOST:PORT`` or ``PORT`` (udpin on 127.0.0.1).

    Raises
    ------
    ValueError
        For anything else.
    """
    raw = str(text).strip()
    mode = "in"
    rest = raw
    for prefix, kind in (("udpin", "in"), ("udpout", "out"), ("udp", "in")):
        if raw.startswith(prefix + ":"):
            mode, rest = kind, raw[len(prefix) + 1:]
            break
    rest = rest[2:] if rest.startswith("//") else rest
    host, _, port_text = rest.rpartition(":")
    host = host or "127.0.0.1"
    if host == "0.0.0.0" and mode == "out":
        raise ValueError(f"cannot send to 0.0.0.0 ({raw!r}); give the vehicle's address")
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(f"bad endpoint {raw!r}: expected udpin:HOST:PORT, udpout:HOST:PORT or PORT") from None
    if not 0 < port < 65536:
        raise ValueError(f"bad endpoint {raw!r}: port {port} outside 1-65535")
    return Endpoint(mode, host, port)
