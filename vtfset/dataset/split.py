"""Subject-disjoint train / val / test splits, deterministic from the subject ids and a seed.

Every subject goes to exactly one split, so no person is seen in training and evaluated on.
Subjects pinned by the manifest's `split` column keep their split. The others are put in a fixed
order, by sha256 of (seed, subject id), and laid end to end along the line [0, 1) cut in the
ratios' proportions, each subject as long as its weight (its hours, clips or 1, per `balance`)
and taking the split under its middle. A subject's place depends only on its own hash and the
weights before it, so adding a subject moves at most the subjects next to a cut.

What is allotted to the free subjects is what the ratios ask of the whole dataset less what pinned
subjects already give each split. A split with a positive ratio that ends empty takes the subject
nearest to its part of the line from the split holding the most subjects; when there are fewer
subjects than such splits the assignment fails with a SplitError naming the counts.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from dataclasses import dataclass

BALANCES = ("hours", "clips", "subjects")


class SplitError(ValueError):
    pass


@dataclass(frozen=True)
class SubjectInfo:
    clips: int
    seconds: float
    forced_split: str | None = None  # from the manifest's `split` column


def subject_rank(subject: str, seed: int) -> str:
    return hashlib.sha256(f"{seed}:{subject}".encode()).hexdigest()


def _weight(info: SubjectInfo, balance: str) -> float:
    return {"hours": info.seconds / 3600, "clips": float(info.clips), "subjects": 1.0}[balance]


def assign_splits(subjects: Mapping[str, SubjectInfo], ratios: Mapping[str, float], seed: int = 0,
                  balance: str = "hours") -> dict[str, str]:
    """{subject: split} for every subject; ratios {split: share} (need not sum to 1; order kept)."""
    if balance not in BALANCES:
        raise SplitError(f"balance {balance!r}: expected one of {BALANCES}")
    if not ratios or any(r < 0 for r in ratios.values()) or sum(ratios.values()) <= 0:
        raise SplitError(f"split ratios {dict(ratios)}: expected non-negative shares with a positive sum")
    if not subjects:
        raise SplitError("no subjects to split")
    names = list(ratios)
    shares = {s: ratios[s] / sum(ratios.values()) for s in names}
    assignment: dict[str, str] = {}
    for subject, info in subjects.items():
        if info.forced_split is not None:
            if info.forced_split not in shares:
                raise SplitError(f"subject {subject!r}: the manifest pins it to split {info.forced_split!r}, "
                                 f"expected one of {names}")
            assignment[subject] = info.forced_split

    weights = {s: max(_weight(info, balance), 0.0) for s, info in subjects.items()}
    # A subject with no speech still takes a place, so that it lands somewhere definite.
    if balance != "subjects":
        smallest = min((w for w in weights.values() if w > 0), default=1.0)
        weights = {s: (w if w > 0 else smallest * 1e-6) for s, w in weights.items()}
    total = sum(weights.values())
    pinned = {name: sum(weights[s] for s, split in assignment.items() if split == name) for name in names}
    wanted = {name: max(shares[name] * total - pinned[name], 0.0) for name in names}
    free = sorted((s for s in subjects if s not in assignment), key=lambda s: subject_rank(s, seed))
    free_total = sum(weights[s] for s in free)

    # The cuts of [0, 1) among splits: each split's length is its share of what the free subjects must give.
    wanted_total = sum(wanted.values())
    cuts, position = {}, 0.0
    for name in names:
        length = (wanted[name] / wanted_total) if wanted_total > 0 else shares[name]
        cuts[name] = (position, position + length)
        position += length
    middles = {}
    position = 0.0
    for subject in free:
        middle = (position + weights[subject] / 2) / free_total
        position += weights[subject]
        middles[subject] = middle
        split = next((name for name in names if cuts[name][0] <= middle < cuts[name][1]), None)
        if split is None:  # at the very end of the line or in a zero-length gap: the last split with room
            split = next(name for name in reversed(names) if cuts[name][1] > cuts[name][0])
        assignment[subject] = split

    needed = [name for name in names if shares[name] > 0]
    for name in needed:
        if any(split == name for split in assignment.values()):
            continue
        counts = {n: sum(1 for s in assignment.values() if s == n) for n in names}
        movable = [s for s in free if counts[assignment[s]] > 1]
        donors = {assignment[s] for s in movable}
        if not movable:
            n_pinned = len(subjects) - len(free)
            raise SplitError(
                f"split {name!r} would be empty: {len(subjects)} subject(s) ({len(free)} free, {n_pinned} pinned by "
                f"the manifest) for {len(needed)} split(s) with a positive ratio "
                f"({', '.join(f'{n} {ratios[n]:g}' for n in names)}); assignment so far: "
                f"{', '.join(f'{n} {counts[n]}' for n in names)}. Add subjects, or set the ratio of {name!r} to 0.")
        largest = max(counts[n] for n in donors)
        donor = next(n for n in names if n in donors and counts[n] == largest)
        lo, hi = cuts[name]
        centre = (lo + hi) / 2
        moved = min((s for s in movable if assignment[s] == donor), key=lambda s: (abs(middles[s] - centre), s))
        assignment[moved] = name
    return dict(sorted(assignment.items()))


def split_sizes(subjects: Mapping[str, SubjectInfo], assignment: Mapping[str, str]) -> dict[str, dict]:
    """Per split: subjects, clips and hours."""
    sizes: dict[str, dict] = {}
    for subject, split in assignment.items():
        info = subjects[subject]
        entry = sizes.setdefault(split, {"subjects": 0, "clips": 0, "hours": 0.0})
        entry["subjects"] += 1
        entry["clips"] += info.clips
        entry["hours"] += info.seconds / 3600
    for entry in sizes.values():
        entry["hours"] = round(entry["hours"], 6)
    return dict(sorted(sizes.items()))
