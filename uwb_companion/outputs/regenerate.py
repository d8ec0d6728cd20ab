"""Regenerate ``outputs/_dialect.py`` from ``uwb_companion.xml`` with pymavlink's mavgen.

Build-time tool, not imported by the daemon. Run it after editing the XML::

    .venv/bin/python -m uwb_companion.outputs.regenerate

``tests/outputs/test_dialect.py`` regenerates into a temporary file and diffs it against the
committed module, so the two cannot drift. mavgen's output is deterministic for one pymavlink
release but differs between releases, so the module records the release that generated it
(``PYMAVLINK_VERSION``); the drift test runs with that release (the ``test`` extra pins it) and
skips, saying why, with another. To move to a new pymavlink: install it, run this, bump the pin
in pyproject.toml's ``test`` extra.

Post-processing (``_postprocess``): the generated module reads ``MAV_IGNORE_CRC`` from the
environment at import, which this package never does (STYLE §2: no environment reads outside
config.py), so that line is pinned to 0; and the ``PYMAVLINK_VERSION`` line is added after
``DIALECT``.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import tempfile
from pathlib import Path

__all__ = ["DIALECT_PY", "DIALECT_XML", "generate", "main"]

HERE = Path(__file__).resolve().parent
DIALECT_XML = HERE / "uwb_companion.xml"
DIALECT_PY = HERE / "_dialect.py"

_ENV_LINE = 'MAVLINK_IGNORE_CRC = os.environ.get("MAV_IGNORE_CRC", 0)'
_PINNED_LINE = "MAVLINK_IGNORE_CRC = 0  # uwb-companion: pinned, no environment reads"


_DIALECT_LINE = 'DIALECT = "dialect"\n'


def _postprocess(text: str, pymavlink_version: str) -> str:
    if _ENV_LINE not in text:
        raise RuntimeError("mavgen output changed: the MAV_IGNORE_CRC line was not found")
    if _DIALECT_LINE not in text:
        raise RuntimeError("mavgen output changed: the DIALECT line was not found")
    version_line = (
        f'PYMAVLINK_VERSION = "{pymavlink_version}"'
        "  # uwb-companion: the mavgen that generated this module\n"
    )
    return text.replace(_ENV_LINE, _PINNED_LINE).replace(
        _DIALECT_LINE, _DIALECT_LINE + version_line, 1
    )


def generate(out_path: Path, xml_path: Path = DIALECT_XML) -> str:
    """Run mavgen (Python3, wire protocol 2.0) on ``xml_path``; write and return the module."""
    from pymavlink.generator import mavgen  # build-time only

    with tempfile.TemporaryDirectory() as tmp:
        raw = Path(tmp) / "dialect.py"
        opts = mavgen.Opts(str(raw), wire_protocol="2.0", language="Python3", validate=True)
        if not mavgen.mavgen(opts, [str(xml_path)]):
            raise RuntimeError(f"mavgen failed on {xml_path}")
        text = _postprocess(
            raw.read_text(encoding="utf-8"), importlib.metadata.version("pymavlink")
        )
    out_path.write_text(text, encoding="utf-8")
    return text


def main(argv: list[str] | None = None) -> int:
    """Command line: regenerate the committed module (or ``--output FILE``)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--output", type=Path, default=DIALECT_PY)
    args = parser.parse_args(argv)
    generate(args.output)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
