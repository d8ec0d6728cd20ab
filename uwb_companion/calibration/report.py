"""Calibration output: the text report, the ``[receivers]`` lines, and editing a config file.

Stage: pure (strings in, strings out; the command does the file I/O).

``apply_to_config_text`` edits only the ``offsets_ticks`` entry (and ``positions_m`` when asked)
of the ``[receivers]`` table of a TOML text, keeping every other line, comment and blank line
as it was; a trailing comment on the replaced line is kept. It handles multi-line arrays, a
missing key (inserted after the table header) and a missing table (appended). The result is
re-parsed and checked: the edited keys hold the new values and nothing else changed.
"""

from __future__ import annotations

import math
import re
import tomllib
from typing import Any, Final

import numpy as np

from uwb_companion.calibration.types import CalibrationResult
from uwb_companion.errors import ConfigError
from uwb_companion.timebase import TICK_M

__all__ = [
    "GAUGE_NOTE",
    "apply_to_config_text",
    "format_report",
    "offsets_toml",
    "receivers_lines",
]

GAUGE_NOTE: Final = (
    "only differences between offsets are observable: the gauge is receiver 0 = 0 "
    "(a common delay on every receiver changes no direction)"
)

_TABLE_RE: Final = re.compile(r"^\s*\[\s*([A-Za-z0-9_.\-\" ]+?)\s*\]\s*(#.*)?$")
_ARRAY_TABLE_RE: Final = re.compile(r"^\s*\[\[")


def _fmt_list(values: np.ndarray[Any, Any], digits: int) -> str:
    return "[" + ", ".join(f"{float(v):.{digits}f}" for v in values) + "]"


def receivers_lines(result: CalibrationResult, *, positions: bool = False) -> list[str]:
    """The exact lines to paste under ``[receivers]`` (offsets, and refined positions)."""
    lines = [f"offsets_ticks = {_fmt_list(result.offsets_ticks, 2)}"]
    if positions:
        rows = ", ".join(_fmt_list(p, 4) for p in result.receivers_m)
        lines.append(f"positions_m = [{rows}]")
    return lines


def offsets_toml(result: CalibrationResult, *, positions: bool, inputs: list[str]) -> str:
    """The ``--out`` file: a valid config fragment (``[receivers]`` only) with the figures as
    comments, so it can be merged into a config or read back with ``tomllib``."""
    std = result.offsets_std_ticks
    out = [
        "# uwb-companion calibrate: per-receiver delay offsets (reported = true + offset, ticks)",
        f"# mode: {result.mode}"
        + (f", range model {result.range_model}" if result.mode == "self" else ""),
        "# inputs: " + ", ".join(inputs),
        f"# {GAUGE_NOTE}",
        "# offset std (ticks): " + ", ".join(f"{v:.2f}" for v in std),
        f"# residual RMS before / after (ticks): {result.residual_before_rms_ticks:.2f} / "
        f"{result.residual_after_rms_ticks:.2f}  (inliers: "
        f"{result.residual_before_inlier_rms_ticks:.2f} / "
        f"{result.residual_after_inlier_rms_ticks:.2f})",
        f"# timestamp scatter after calibration: {result.sigma_ticks:.2f} ticks "
        "(compare [receivers].sigma_ticks)",
        f"# condition number {result.condition_number:.3g}; packets used {result.packets_used} "
        f"of {result.packets_total}; receptions rejected as outliers "
        f"{result.receptions_rejected} of {result.receptions_used}",
    ]
    if positions and result.receivers_std_m is not None:
        delta = result.receivers_m - result.initial_receivers_m
        out.append(
            "# position change (mm): "
            + "; ".join(", ".join(f"{1e3 * v:+.1f}" for v in d) for d in delta)
        )
        out.append(
            "# position std (mm): "
            + "; ".join(", ".join(f"{1e3 * v:.1f}" for v in d) for d in result.receivers_std_m)
        )
    out.append("")
    out.append("[receivers]")
    out.extend(receivers_lines(result, positions=positions))
    out.append("")
    return "\n".join(out)


def _emitter_name(key: int) -> str:
    """Emitter keys above 0xFFFF are ``recording << 16 | emitter_id`` (several inputs)."""
    return f"{key & 0xFFFF} (input {key >> 16})" if key > 0xFFFF else str(key)


def format_report(result: CalibrationResult, *, positions: bool) -> str:
    """A human-readable report for the terminal."""
    s = result.offsets_ticks.shape[0]
    mode = (
        "surveyed (emitter positions known)"
        if result.mode == "surveyed"
        else f"self-calibration (directions estimated, range model {result.range_model})"
    )
    lines = [
        f"calibration: {mode}",
        f"packets used {result.packets_used} of {result.packets_total}; receptions "
        f"{result.receptions_used}, rejected as outliers {result.receptions_rejected}",
        f"condition number {result.condition_number:.3g}; iterations {result.iterations}"
        + ("" if result.converged else " (not converged)"),
        f"gauge: {GAUGE_NOTE}",
        "",
        "receiver   offset (ticks)     std   (mm)   residual RMS before -> after (ticks)",
    ]
    lines.extend(
        f"{j:8d}   {result.offsets_ticks[j]:+10.2f}   {result.offsets_std_ticks[j]:8.2f}"
        f"  {1e3 * result.offsets_ticks[j] * TICK_M:+6.0f}"
        f"   {result.residual_before_per_receiver_ticks[j]:8.2f} -> "
        f"{result.residual_after_per_receiver_ticks[j]:.2f}"
        for j in range(s)
    )
    lines += [
        "",
        f"residual RMS before -> after: {result.residual_before_rms_ticks:.2f} -> "
        f"{result.residual_after_rms_ticks:.2f} ticks (inliers "
        f"{result.residual_before_inlier_rms_ticks:.2f} -> "
        f"{result.residual_after_inlier_rms_ticks:.2f})",
        f"timestamp scatter after calibration: {result.sigma_ticks:.2f} ticks",
    ]
    if result.emitter_ranges_m:
        lines.append(
            "estimated range per emitter (m): "
            + ", ".join(
                f"{_emitter_name(k)}: {v:.1f}" if math.isfinite(v) else f"{_emitter_name(k)}: far"
                for k, v in result.emitter_ranges_m.items()
            )
        )
    if positions and result.receivers_std_m is not None:
        lines.append("refined receiver positions (m, body FRD), change and std (mm):")
        delta = result.receivers_m - result.initial_receivers_m
        for j in range(s):
            p, d, e = result.receivers_m[j], delta[j], result.receivers_std_m[j]
            lines.append(
                f"{j:8d}   ({p[0]:+.4f}, {p[1]:+.4f}, {p[2]:+.4f})   change "
                f"({1e3 * d[0]:+.1f}, {1e3 * d[1]:+.1f}, {1e3 * d[2]:+.1f})   std "
                f"({1e3 * e[0]:.1f}, {1e3 * e[1]:.1f}, {1e3 * e[2]:.1f})"
            )
    lines.extend(f"note: {n}" for n in result.notes)
    lines += ["", "paste under [receivers] in your config:", ""]
    lines.extend("  " + ln for ln in receivers_lines(result, positions=positions))
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# editing a config file


def _bracket_depth(line: str) -> int:
    """Net ``[`` minus ``]`` outside strings and comments."""
    depth = 0
    quote = ""
    for ch in line:
        if quote:
            if ch == quote:
                quote = ""
            continue
        if ch in "\"'":
            quote = ch
        elif ch == "#":
            break
        elif ch == "[":
            depth += 1
        elif ch == "]":
            depth -= 1
    return depth


def _trailing_comment(line: str) -> str:
    quote = ""
    for i, ch in enumerate(line):
        if quote:
            if ch == quote:
                quote = ""
            continue
        if ch in "\"'":
            quote = ch
        elif ch == "#":
            return line[i:]
    return ""


def _replace_key(lines: list[str], lo: int, hi: int, key: str, new_line: str) -> list[str]:
    """Replace ``key = ...`` (possibly spanning lines) within lines[lo:hi], or insert it."""
    key_re = re.compile(rf"^\s*{re.escape(key)}\s*=")
    for i in range(lo, hi):
        if key_re.match(lines[i]):
            j = i
            depth = _bracket_depth(lines[i].split("=", 1)[1])
            while depth > 0 and j + 1 < len(lines):
                j += 1
                depth += _bracket_depth(lines[j])
            comment = _trailing_comment(lines[j])
            indent = lines[i][: len(lines[i]) - len(lines[i].lstrip())]
            repl = indent + new_line + (("  " + comment) if comment else "")
            return [*lines[:i], repl, *lines[j + 1 :]]
    # not present: insert after the header (and any comment lines right after it)
    at = lo
    while at < hi and lines[at].lstrip().startswith("#"):
        at += 1
    return [*lines[:at], new_line, *lines[at:]]


def _receivers_span(lines: list[str]) -> tuple[int, int] | None:
    """(first line after ``[receivers]``, end of the table) or None."""
    start = -1
    for i, ln in enumerate(lines):
        if _ARRAY_TABLE_RE.match(ln):
            if start >= 0:
                return start, i
            continue
        m = _TABLE_RE.match(ln)
        if m:
            if start >= 0:
                return start, i
            if m.group(1).strip() == "receivers":
                start = i + 1
    return (start, len(lines)) if start >= 0 else None


def _without(table: dict[str, Any], keys: tuple[str, ...]) -> dict[str, Any]:
    out = dict(table)
    rec = dict(out.get("receivers", {}))
    for k in keys:
        rec.pop(k, None)
    out["receivers"] = rec
    return out


def apply_to_config_text(
    text: str,
    offsets_ticks: np.ndarray[Any, Any],
    *,
    positions_m: np.ndarray[Any, Any] | None = None,
    source: str = "<config>",
) -> str:
    """``text`` with ``[receivers].offsets_ticks`` (and ``positions_m``) set; all else kept."""
    try:
        before = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from exc
    newline = "\r\n" if "\r\n" in text else "\n"
    lines = text.splitlines()
    edits = [("offsets_ticks", f"offsets_ticks = {_fmt_list(np.asarray(offsets_ticks), 2)}")]
    if positions_m is not None:
        rows = ", ".join(_fmt_list(p, 4) for p in np.asarray(positions_m))
        edits.append(("positions_m", f"positions_m = [{rows}]"))
    for key, new_line in edits:
        span = _receivers_span(lines)
        if span is None:
            if lines and lines[-1].strip():
                lines.append("")
            lines += ["[receivers]"]
            span = (len(lines), len(lines))
        lines = _replace_key(lines, span[0], span[1], key, new_line)
    out = newline.join(lines) + (newline if text.endswith(("\n", "\r")) or not text else "")
    try:
        after = tomllib.loads(out)
    except tomllib.TOMLDecodeError as exc:  # pragma: no cover - a bug in this editor
        raise ConfigError(
            f"{source}: editing produced invalid TOML ({exc}); file left alone"
        ) from exc
    keys = tuple(k for k, _ in edits)
    if _without(before, keys) != _without(after, keys):
        raise ConfigError(
            f"{source}: editing would change more than [receivers] {', '.join(keys)}; "
            "file left alone (edit it by hand with the lines printed above)"
        )
    got = after.get("receivers", {}).get("offsets_ticks")
    want = [round(float(v), 2) for v in np.asarray(offsets_ticks)]
    if got is None or [round(float(v), 2) for v in got] != want:
        raise ConfigError(
            f"{source}: editing did not set [receivers].offsets_ticks; file left alone"
        )
    return out
