"""`vtfset qa calibrate W`: every QA metric's distribution over a workspace's rendered clips, the
share of clips each flag catches, and thresholds at chosen percentiles as a recipe fragment.

Run it on a corpus of clips known to be good (your own, or the calibration set of docs/qa-guide.md):
a threshold at the 95th percentile of good clips flags about 1 in 20 of them. Whether a threshold
still catches the defects it is for is a separate question, answered by the injected-defect tests
(tests/test_qa_defects.py) and the table in docs/qa-guide.md.
"""

from __future__ import annotations

import numpy as np


PERCENTILES = (5, 10, 50, 90, 95)
# Below this many clips a 95th percentile is the largest clip or next to it: the thresholds are
# printed with a warning to measure on more (20 clips put one beyond the 95th).
MIN_CLIPS = 20
# A threshold that would flag more than this share of the clips it was measured on (good ones, by
# assumption) is no threshold: it is left out, with the reason.
MAX_FLAGGED_SHARE = 0.5


def calibrate(records: dict[str, dict], config, flags, percentile: float = 95.0) -> dict:
    """records: {clip: the render stage's result}; flags: the declared vtfset.qa.flag.Flag objects
    (`vtfset.stages.declared_flags`), each measured when it has a threshold. Returns metrics, flags
    and suggestions."""
    metrics, suggestions, refused = {}, {}, {}
    for t in (f for f in flags if f.threshold is not None):
        values = [r["metrics"].get(t.figure) for r in records.values()]
        values = np.array([abs(v) if t.absolute else v for v in values if v is not None], dtype=np.float64)
        current = t.setting(config)
        row = {"key": t.threshold, "flag": t.name, "worse": t.worse, "clips": int(len(values)), "threshold": current,
               "threshold_in_metric_units": current * t.scale}
        if len(values):
            row.update({f"p{p}": round(float(np.percentile(values, p)), 4) for p in PERCENTILES})
            past = values > current * t.scale if t.worse == "above" else values < current * t.scale
            row["past_threshold"] = round(float(past.mean()), 3)
            if values.max() > values.min():  # every clip alike (all 0, say) gives no threshold to set
                at = float(f"{np.percentile(values, percentile if t.worse == 'above' else 100 - percentile) / t.scale:.3g}")
                share = float((values > at * t.scale).mean() if t.worse == "above" else (values < at * t.scale).mean())
                if share > MAX_FLAGGED_SHARE:
                    refused[t.threshold] = f"{at!r} would flag {share:.0%} of these clips"
                else:
                    suggestions[t.threshold] = at
        metrics[t.figure] = row
    raised: dict[str, int] = {}
    for record in records.values():
        for flag in record.get("flags", []):
            raised[flag] = raised.get(flag, 0) + 1
    warning = (f"only {len(records)} clips: a threshold at the {percentile:g}th percentile needs at least {MIN_CLIPS} "
               "good clips to mean anything; measure on more before pasting these" if len(records) < MIN_CLIPS else None)
    return {"clips": len(records), "percentile": percentile, "metrics": metrics,
            "flags": {f: {"clips": n, "share": round(n / len(records), 3)} for f, n in sorted(raised.items())},
            "suggested": suggestions, "refused": refused, "warning": warning}


def fragment(report: dict, workdir: str) -> str:
    """The suggestions as TOML to paste into a recipe, by section."""
    lines = [f"# vtfset qa calibrate {workdir}: {report['clips']} clips, thresholds at the "
             f"{report['percentile']:g}th percentile (the {100 - report['percentile']:g}th where lower is worse)"]
    if report["warning"]:
        lines.append(f"# WARNING: {report['warning']}")
    lines += [f"# not suggested: {key} = {why}" for key, why in report["refused"].items()]
    sections: dict[str, list[str]] = {}
    for key, value in report["suggested"].items():
        section, name = key.rsplit(".", 1)
        sections.setdefault(section, []).append(f"{name} = {value!r}")
    for section, entries in sections.items():
        lines += ["", f"[{section}]", *entries]
    return "\n".join(lines) + "\n"


def format_report(report: dict) -> str:
    head = f"{'metric':<20} {'clips':>5} " + " ".join(f"{'p' + str(p):>8}" for p in PERCENTILES) + \
           f" {'threshold':>10} {'past it':>8}  flag"
    lines = [head]
    for metric, row in report["metrics"].items():
        if not row["clips"]:
            lines.append(f"{metric:<20} {0:>5}  (not measured on any clip)")
            continue
        lines.append(f"{metric:<20} {row['clips']:>5} " + " ".join(f"{row['p' + str(p)]:>8.4g}" for p in PERCENTILES) +
                     f" {row['threshold_in_metric_units']:>10.4g} {row['past_threshold']:>8.0%}  {row['flag']}")
    lines.append("(the threshold in the metric's units; a metric equal on every clip gets no suggestion)")
    lines.append("")
    lines.append("flags raised: " + (", ".join(f"{f} {v['clips']}/{report['clips']} ({v['share']:.0%})"
                                             for f, v in report["flags"].items()) or "none"))
    if report["warning"]:
        lines.append(f"warning: {report['warning']}")
    return "\n".join(lines)
