"""``svflash check capture=DIR [json=FILE] [mesh=FILE] [out=DIR] ...``: what a capture holds and
what it lacks (the checks: ``svflash.check``). Exit status 1 when the report lists errors."""
from __future__ import annotations

from pathlib import Path
from typing import List

from svflash.check import CheckOptions, check_capture
from svflash.config import ConfigError, parse_options
from svflash.io.outputs import write_json_summary

__all__ = ["command_check"]


def command_check(arguments: List[str]) -> int:
    options = parse_options(CheckOptions, arguments, "check")
    if options.no_flash and not Path(options.no_flash).is_dir():
        raise ConfigError(f"no_flash={options.no_flash}: no such folder; give the folder of the photos taken "
                          "without the flash (or leave no_flash= out for DIR/no_flash)")
    report, _ = check_capture(options)
    _print_report(report)
    write_json_summary(options.json, report)
    return 1 if report["errors"] else 0


def _print_report(report: dict) -> None:
    lines = [f"capture {report['capture']}: {report['photos']} photos from {report['files']} files"
             + (f", {report['size'][0]}x{report['size'][1]}" if "size" in report else "")]
    if report["possible_brackets"]:
        lines.append("  possible brackets (not merged): " + ", ".join(
            f"{k} ({len(v)} files)" for k, v in list(report["possible_brackets"].items())[:5]))
    if report["brackets"]:
        lines.append(f"  brackets: {len(report['brackets'])} " +
                     ", ".join(f"{k} ({len(v)} files)" for k, v in list(report["brackets"].items())[:5]))
    exposures = [e["relative_exposure"] for e in report["exposures"].values()]
    if exposures:
        lines.append(f"  relative exposure: {min(exposures):.4g} .. {max(exposures):.4g}")
    if "saturated_fraction" in report:
        worst = sorted(report["saturated_fraction"].items(), key=lambda item: -item[1])[:3]
        lines.append("  saturated (in mask), worst: " + ", ".join(f"{n} {v:.2%}" for n, v in worst))
    clipped = report.get("clipped_exr", {})
    if clipped:
        from svflash.errors import some_of
        from svflash.io.radiometry import clip_level_text

        lines.append(f"  clipped flat (EXR, counted as saturated): {len(clipped)} files, " +
                     some_of((f"{n} at {clip_level_text(v)}" for n, v in clipped.items()), shown=3))
    for pair in report.get("flash_snr", []):
        lines.append(f"  flash SNR {pair.get('photo', '?')} / {pair['no_flash']}: " +
                     (f"{pair['snr_db']:.1f} dB" if "snr_db" in pair else pair["error"]))
    coverage = report.get("coverage")
    if coverage:
        lines.append(f"  specular coverage: {coverage['lacking_fraction']:.1%} of {coverage['vertices']} vertices "
                     f"have no sample with θh <= {coverage['threshold_deg']:g}° ({coverage['unobserved']} unobserved)"
                     f"; maps: {coverage['ply']}, {coverage['png']}")
        for s in coverage["suggested_directions"]:
            lines.append("    add photos from direction [" + ", ".join(f"{v:+.2f}" for v in s["direction"]) +
                         "] (camera at [" + ", ".join(f"{v:.3f}" for v in s["camera_position"]) +
                         f"]) would cover {s['covers']:.0%} of the lacking vertices"
                         + (f" ({s['covers_unobserved']:.0%} of the unobserved)" if coverage["unobserved"] else ""))
    for warning in report["warnings"]:
        lines.append(f"  warning: {warning}")
    for error in report["errors"]:
        lines.append(f"  error: {error}")
    print("\n".join(lines))

