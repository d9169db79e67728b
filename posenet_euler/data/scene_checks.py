"""What a scene's split files list more than once: a frame listed twice in one split (a
duplicated line of a Cambridge / PoseNet pose list, a sequence named twice in a 7-Scenes split
file) is trained on, or scored, twice; a frame in both splits is tested on what it was trained
on.  PoseNet's scripts take either without a word; here both are counted into the pose report
(``duplicate_frames``, ``frames_in_both_splits``) and logged as warnings with the counts and the
first example, and the LMDB is still built as listed (the user may mean it)."""
from __future__ import annotations

from collections import Counter

from .. import log


def frame_counts(scene) -> dict:
    """{split: {"duplicate_frames": n, "frames_in_both_splits": m, "examples": {...}}}: n extra
    listings of frames already listed in that split, m distinct frames also in the other split."""
    names = {split: [f.name for f in frames] for split, frames in scene.frames.items()}
    where = {split: {} for split in names}
    for split, frames in scene.frames.items():
        for f in frames:
            where[split].setdefault(f.name, []).append(f.source)
    out = {}
    for split, listed in names.items():
        counts = Counter(listed)
        dups = [n for n in listed if counts[n] > 1]
        others = set().union(*(set(v) for k, v in names.items() if k != split))
        both = [n for n in dict.fromkeys(listed) if n in others]
        examples = {}
        if dups:
            examples["duplicate"] = (dups[0], where[split][dups[0]][:2])
        if both:
            examples["both"] = both[0]
        out[split] = {"duplicate_frames": sum(c - 1 for c in counts.values()),
                      "frames_in_both_splits": len(both), "examples": examples}
    return out


def add_to_reports(scene, reports: dict, say=log.warning) -> list[str]:
    """Put the counts of :func:`frame_counts` into each split's report and log a warning for
    each non-zero one (``say=None``: only returned); returns the warnings."""
    said = []
    for split, c in frame_counts(scene).items():
        if split in reports:
            reports[split]["duplicate_frames"] = c["duplicate_frames"]
            reports[split]["frames_in_both_splits"] = c["frames_in_both_splits"]
        if c["duplicate_frames"]:
            name, at = c["examples"]["duplicate"]
            said.append(f"{scene.name} {split}: {c['duplicate_frames']} frame listing(s) repeat a "
                        f"frame already listed (first: {name}, at {' and '.join(at)}); each is "
                        f"used as often as it is listed")
        if c["frames_in_both_splits"] and split == "test":
            said.append(f"{scene.name}: {c['frames_in_both_splits']} test frame(s) are also train "
                        f"frames (first: {c['examples']['both']}); the test error on them is not "
                        f"a relocalization error")
    for line in said if say else ():
        say(line)
    return said
