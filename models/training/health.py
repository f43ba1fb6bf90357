"""Loud warnings about a training run whose held-out figures cannot be trusted or whose classifier learned
nothing: an empty test part, a class missing from it, a LaNANN that collapsed to one answer."""

from __future__ import annotations

from typing import Mapping

from models.classes import CLASSES

# A classifier within this many points of always answering the majority class has learned (almost) nothing.
COLLAPSE_MARGIN = 0.02


def part_warnings(fig: Mapping | None, part: str, *, classes: tuple[int, ...]) -> list[str]:
    """Warnings about the held-out ``part`` (its figures from :func:`models.evaluate.metrics`, None: no rows).
    ``classes``: the classes the training data holds (a class the data lacks cannot be missing from a part)."""
    if fig is None or fig["n"] == 0:
        return [f"the {part} part is empty: no held-out figures"]
    out = []
    counts = {c: fig["n_los"] if c == 0 else fig["n_nlos"] for c in classes}
    for c in CLASSES:
        if c in counts and counts[c] == 0:
            out.append(f"the {part} part has no {c.label} rows: its {c.label} figures are n/a")
    if len(classes) == 2:
        out += collapse_warnings(fig, part)
    return out


def collapse_warnings(fig: Mapping, part: str) -> list[str]:
    """A LaNANN whose p(LoS) never crosses 0.5 on ``part``, or whose accuracy is within :data:`COLLAPSE_MARGIN` of
    the majority class's share there."""
    conf = fig["confusion"]
    n = sum(conf.values())
    if n == 0 or fig["accuracy"] is None:
        return []
    called_los = conf["los_as_los"] + conf["nlos_as_los"]
    if called_los in (0, n):
        answer = "LoS" if called_los == n else "NLoS"
        return [f"LaNANN collapsed on the {part} part: it calls every range {answer} (p(LoS) never crosses 0.5)"]
    n_los = conf["los_as_los"] + conf["los_as_nlos"]
    majority = max(n_los, n - n_los) / n
    if fig["accuracy"] - majority <= COLLAPSE_MARGIN:
        return [f"LaNANN collapsed on the {part} part: accuracy {fig['accuracy']:.3f} is within "
                f"{COLLAPSE_MARGIN * 100:.0f} points of the majority class's share {majority:.3f}"]
    return []
