"""Print the parameter list served to ground stations as a Markdown table.

Usage: ``python -m firmware_py.mavlink.paramlist > params.md``. The table comes from the
same declarations the parameter service serves (index order included), so it cannot
drift from what QGroundControl, MAVSDK or MAVProxy will list.
"""

from __future__ import annotations

from firmware_py.params import ParamStore, all_param_defs

from .param_service import param_table_markdown

__all__ = ["main"]


def main() -> None:
    """Write the table to standard output."""
    print(param_table_markdown(ParamStore(all_param_defs())), end="")


if __name__ == "__main__":
    main()
