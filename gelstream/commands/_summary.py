"""The short summary printed at the end of ``run``, ``demo`` and ``replay``."""

from __future__ import annotations

from typing import Any

EXIT_EARLY = 3
"""Exit status of a run that ended for another reason than 'completed' (the files are still valid)."""


def print_summary(summary: dict[str, Any], *, title: str) -> None:
    """Frames, mean strain, events, timings and file paths, a few lines on stdout."""
    stop = summary.get("run_stop", {})
    counts = stop.get("counts", {})
    bad = bad_input_by_stage(counts)
    mean = summary.get("mean_hencky_areal")
    cum = summary.get("final_metrics", {}).get("hencky_areal_cum")
    lines = [
        f"{title}: run {stop.get('run_id', '?')} {stop.get('reason', '?')}",
        f"  frames recorded {summary.get('frames', 0)}, pairs analysed {summary.get('results', 0)}",
        "  mean areal Hencky strain per step "
        + (f"{mean:+.5f}" if mean is not None else "n/a")
        + (f", accumulated {cum:+.4f}" if cum is not None else ""),
    ]
    unfollowed = (stop.get("analysis_summary") or {}).get("n_unfollowed_pairs")
    if unfollowed:
        lines.append(f"  pairs the PIV did not follow: {int(unfollowed)} (the gel moved beyond its windows; their "
                     "strain is missing from the accumulated strain: metrics/unfollowed_pair; take frames more often)")
    events = summary.get("events", [])
    if events:
        lines.append("  events: " + ", ".join(f"{e['kind']} @ frame {e['frame']}" for e in events))
    else:
        lines.append("  events: none")
    unc = stop.get("uncaging") or {}
    if unc.get("note"):
        lines.append(f"  t = 0: {unc['note']}")
    tim = summary.get("timings", {})
    for which in ("median", "p95"):
        sel = {k.replace(f"_{which}_s", ""): v for k, v in tim.items() if k.endswith(f"_{which}_s")}
        if sel:
            lines.append(f"  timings ({which}): " + ", ".join(f"{k} {v * 1e3:.1f} ms" for k, v in sel.items()))
    if bad:
        total = sum(sum(per.values()) for per in bad.values())
        lines.append(f"  bad input counted: {total} (" + "; ".join(
            f"{stage} " + ", ".join(f"{k} {v}" for k, v in sorted(per.items())) for stage, per in bad.items()) + ")")
    flagged = {k: v for k, v in counts.items() if v and any(w in k for w in ("nonfinite", "blank", "clipped"))}
    if flagged:
        lines.append("  flagged frames: " + ", ".join(f"{k} {v}" for k, v in sorted(flagged.items())))
    if stop.get("gaps"):
        lines.append(f"  gaps (seq): {stop['gaps']}: frames are missing from this run (exit status {EXIT_EARLY})")
    for f in summary.get("files", []):
        lines.append(f"  wrote {f}")
    print("\n".join(lines), flush=True)


def bad_input_by_stage(counts: dict[str, Any]) -> dict[str, dict[str, int]]:
    """The non-zero ``bad_*`` counters of every stage: run_stop keeps the source's bare, the others' prefixed."""
    out: dict[str, dict[str, int]] = {}
    for key, value in counts.items():
        if not value or "bad_" not in key or key.endswith("bad_messages"):
            continue
        stage, _, name = key.partition("bad_")
        out.setdefault(stage.rstrip("_") or "source", {})["bad_" + name] = int(value)
    return out


def exit_status(summary: dict[str, Any]) -> int:
    """0 for a completed run without gaps, 130 when interrupted, `EXIT_EARLY` otherwise (gaps included)."""
    stop = summary.get("run_stop", {})
    reason = stop.get("reason", "")
    if reason == "completed":
        return EXIT_EARLY if stop.get("gaps") else 0
    return 130 if reason == "interrupted" else EXIT_EARLY
