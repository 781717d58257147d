"""The GCS link's signing on the command line of ``mmc-autopilot`` and ``mmc-sitl``.

Three set-ups (docs/gcs.md, "Signing"):

* default: the GCS link is *signing-capable without a key*. It accepts unsigned frames until a
  ground station's SETUP_SIGNING (MAVProxy ``signing setup``, QGroundControl) sets a key; the
  key is then written to the instance's key file and loaded at every later start, so a
  restart never reopens the link. The key file of instance N is
  ``$XDG_STATE_HOME/mmc-birotor/instance-N/gcs-signing.key`` (``~/.local/state/...``).
* ``--gcs-signing-key-file FILE``: the link signs from the start with the key in FILE, which
  must exist (a typo must not leave the link open); ``{instance}`` in FILE is replaced by the
  instance number. With ``--gcs-signing-passphrase P`` the key is SHA-256(P), as
  QGroundControl and MAVProxy derive it, and it is written to FILE (or to the default key
  file), owner-only, replacing what was there.
* ``--no-gcs-signing``: the link never signs and ignores SETUP_SIGNING.

A key file is refused (exit status 2) when it is missing (given explicitly), not a regular
file, unreadable, accessible to other users, malformed or all zeros.
"""

from __future__ import annotations

import argparse
import logging
import os
from pathlib import Path

from .signing import Signing, SigningError, key_from_passphrase, load_key, save_key

__all__ = ["add_gcs_signing_options", "default_key_file", "gcs_signing", "gcs_signing_argv", "key_file_of",
           "prepare_gcs_signing"]

log = logging.getLogger(__name__)


def add_gcs_signing_options(parser: argparse.ArgumentParser) -> None:
    """Declare ``--gcs-signing-key-file``, ``--gcs-signing-passphrase`` and ``--no-gcs-signing``."""
    parser.add_argument("--gcs-signing-key-file", metavar="FILE",
                        help="sign the GCS link with the key in FILE (32 raw bytes or 64 hex digits, mode 0600; "
                             "{instance} is replaced by the instance number). Default: signing-capable without a "
                             "key, a SETUP_SIGNING sets it and it persists in ~/.local/state/mmc-birotor/"
                             "instance-N/gcs-signing.key")
    parser.add_argument("--gcs-signing-passphrase", metavar="TEXT",
                        help="write SHA-256(TEXT) (QGroundControl's and MAVProxy's key) to the key file, owner-only, "
                             "and sign the GCS link with it")
    parser.add_argument("--no-gcs-signing", action="store_true",
                        help="the GCS link never signs and ignores SETUP_SIGNING")


def default_key_file(instance: int) -> Path:
    """The key file of instance ``instance`` when none is given: in the user's state folder."""
    base = os.environ.get("XDG_STATE_HOME", "")
    root = Path(base) if os.path.isabs(base) else Path.home() / ".local" / "state"
    return root / "mmc-birotor" / f"instance-{int(instance)}" / "gcs-signing.key"


def key_file_of(args: argparse.Namespace, instance: int) -> Path:
    """The key file these options name for ``instance`` (given, or the default)."""
    given = getattr(args, "gcs_signing_key_file", None)
    if given:
        return Path(str(given).replace("{instance}", str(int(instance)))).expanduser()
    return default_key_file(instance)


def _gcs_link(args: argparse.Namespace) -> bool:
    return getattr(args, "autopilot", "real") == "real" and not getattr(args, "no_gcs", False)


def _check_key(path: Path) -> bytes:
    key = load_key(path)
    if key == bytes(32):
        raise SigningError(f"key file {path}: an all-zero key switches signing off; delete the file instead")
    return key


def prepare_gcs_signing(args: argparse.Namespace, instance: int) -> str | None:
    """Check the signing options, write the passphrase's key, and say what the GCS link will do.

    Afterwards ``args`` names the key file written (``gcs_signing_key_file``) and no longer
    holds the passphrase, so what is handed on to a child process is the file, not the text.

    Returns
    -------
    str or None
        One line for the start-up banner; None when the run has no GCS link.

    Raises
    ------
    SigningError
        For bad options or an unusable key file (a usage error).
    """
    off = getattr(args, "no_gcs_signing", False)
    passphrase = getattr(args, "gcs_signing_passphrase", None)
    given = getattr(args, "gcs_signing_key_file", None)
    if off and (passphrase is not None or given):
        raise SigningError("--no-gcs-signing goes with neither --gcs-signing-key-file nor --gcs-signing-passphrase")
    if not _gcs_link(args):
        return None
    if off:
        return "GCS link unsigned (--no-gcs-signing: SETUP_SIGNING is ignored)"
    path = key_file_of(args, instance)
    if passphrase is not None:
        if not passphrase:
            raise SigningError("--gcs-signing-passphrase: the passphrase is empty")
        key = key_from_passphrase(passphrase)
        try:
            old = load_key(path) if path.exists() else None
        except SigningError:
            old = None
        if old is not None and old != key:
            log.warning("replacing the signing key in %s with the passphrase's", path)
        try:
            save_key(path, key)
        except OSError as exc:
            raise SigningError(f"cannot write the key file {path}: {exc.strerror or exc}") from None
        args.gcs_signing_passphrase = None
        args.gcs_signing_key_file = str(path)
        return f"GCS link signed (key from the passphrase, in {path})"
    if given and not path.exists():
        raise SigningError(f"key file {path}: no such file (--gcs-signing-passphrase creates it; without "
                           "--gcs-signing-key-file a SETUP_SIGNING provisions the default key file)")
    if given or path.exists():
        _check_key(path)
        return f"GCS link signed (key file {path}); unsigned frames are refused"
    return f"GCS link unsigned until a SETUP_SIGNING sets a key (it will be kept in {path})"


def gcs_signing(args: argparse.Namespace, instance: int) -> Signing | None:
    """The GCS link's :class:`Signing` for these options (None: ``--no-gcs-signing``).

    Raises
    ------
    SigningError
        If an explicitly given key file is missing or any key file is unusable.
    """
    if getattr(args, "no_gcs_signing", False):
        return None
    path = key_file_of(args, instance)
    if getattr(args, "gcs_signing_passphrase", None):
        return Signing(key=key_from_passphrase(args.gcs_signing_passphrase), key_file=path)
    if getattr(args, "gcs_signing_key_file", None) or path.exists():
        return Signing(key=_check_key(path), key_file=path)
    return Signing(key_file=path)


def gcs_signing_argv(args: argparse.Namespace) -> list[str]:
    """The signing options a launcher hands on to ``mmc-autopilot`` (after :func:`prepare_gcs_signing`)."""
    if getattr(args, "no_gcs_signing", False):
        return ["--no-gcs-signing"]
    if getattr(args, "gcs_signing_key_file", None):
        return ["--gcs-signing-key-file", str(args.gcs_signing_key_file)]
    return []
