"""A QA flag as its stage declares it (`Stage.flags`): the one place a flag's name, figure, threshold,
direction and meaning are written. `vtfset qa flags` lists them; QA's suspicion, `vtfset qa
calibrate`'s table and docs/qa-guide.md's table are derived from them, and the runner fails an item
whose result raises a flag its stage did not declare."""

from __future__ import annotations

from dataclasses import dataclass
from functools import reduce

WORSE = ("above", "below")


@dataclass(frozen=True)
class Flag:
    name: str  # what a clip's record, the shards and the review page carry
    figure: str | None  # the key of the clip's QA metrics it is judged by (None: a test of the stage's own)
    threshold: str | None  # the recipe key of its threshold, "section.key"
    worse: str | None  # "above" or "below": which side of the threshold raises it (None: no threshold)
    meaning: str  # what it tells a reviewer
    scale: float = 1.0  # figure units per threshold unit (sync_lag_ms against sync.max_offset_s)
    absolute: bool = False  # judged by its size (a lag either way)

    def __post_init__(self):
        if (self.figure is None) != (self.threshold is None) or (self.figure is None) != (self.worse is None):
            raise ValueError(f"flag {self.name}: a figure, a threshold and a direction go together")
        if self.worse is not None and self.worse not in WORSE:
            raise ValueError(f"flag {self.name}: worse {self.worse!r}, expected one of {WORSE}")

    def setting(self, config) -> float | None:
        """The threshold as the recipe's config sets it (None: the flag has none)."""
        if self.threshold is None:
            return None
        return float(reduce(getattr, self.threshold.split("."), config))

    def limit(self, config) -> float | None:
        """The threshold in the figure's units."""
        value = self.setting(config)
        return None if value is None else value * self.scale

    def row(self, stage: str, config) -> dict:
        return {"name": self.name, "stage": stage, "figure": self.figure, "threshold": self.threshold,
                "value": self.setting(config), "worse": self.worse, "scale": self.scale, "absolute": self.absolute,
                "meaning": self.meaning}


def flags_table(rows: list[dict]) -> str:
    """The flags as a Markdown table (`vtfset qa flags`, docs/qa-guide.md's table)."""
    lines = ["| flag | stage | figure | threshold | raised when | meaning |", "|---|---|---|---|---|---|"]
    for r in rows:
        if r["threshold"] is None:
            judged, when = "-", "the stage's own test fails"
        else:
            judged = f"`{r['threshold']}` = {r['value']:g}" if r["value"] is not None else f"`{r['threshold']}`"
            figure = f"abs({r['figure']})" if r["absolute"] else r["figure"]
            bound = "it" if r["scale"] == 1 else f"{r['scale']:g} x it"
            when = f"{figure} {r['worse']} {bound}"
        figure = f"`{r['figure']}`" if r["figure"] else "-"
        lines.append(f"| `{r['name']}` | {r['stage']} | {figure} | {judged} | {when} | {r['meaning']} |")
    return "\n".join(lines)
