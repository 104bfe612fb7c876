"""Which cup a policy lifts: ``python -m t2mem_evaluation.cup_choice``.

    python -m t2mem_evaluation.cup_choice EVAL [EVAL ...] [--out FILE.json]

``EVAL`` is a ``t2mem-eval`` output (its ``eval.json``, or the folder holding it) of a cup task
(VideoUnmask, ButtonUnmask). The evaluation records each episode's outcome as the environment
reports it ("lifted wrong cup (red)", "lifted the cup hiding the green cube", "step limit
reached"); the layout is a pure function of the environment seed (``CupGameTask.draw_cups``), so
the cup lifted and where it stood once the cups settled (after the layout's swaps) follow from
the record alone, with no rollout.

Per condition, a table of where the prompted cup stood (its place along x among the cups, 1 at
the lowest x) against the place of the cup lifted, or none (the episode ended without a lift:
the step limit). Beside it:

* ``lifts``: the episodes that lifted a cup; ``right``: of which the prompted one;
* ``right_of_lifts``: ``right / lifts``; a policy that picks at random among 3 cups gets 1/3;
* ``modal_place`` and ``modal_share``: the place lifted most often and its share of the lifts;
  a policy that goes to one place whatever the prompt and the memory (the average layout's cup)
  has a share near 1 there.

A memory that tells the cups apart shows as ``right_of_lifts`` near 1 with the lifts spread over
the places as the prompted cups are; one that does not, as the share of one place.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from t2mem_client.tasks import TASKS
from t2mem_client.tasks.cups import CupEpisode, CupGameTask

WRONG = re.compile(r"^lifted wrong cup \((?P<color>\w+)\)$")
RIGHT = re.compile(r"^lifted the cup hiding the (?P<color>\w+) cube$")


class CupChoiceError(ValueError):
    """An evaluation record this diagnostic cannot read (the message names the field)."""


def settled_places(slots: Sequence[Sequence[float]], swaps: Sequence[Sequence[int]]) -> list[int]:
    """Each cup's place along x once the cups settled: 0 at the lowest x.

    ``slots`` [cups, 2] (m) and ``swaps`` as a layout draws them (``CupEpisode.params()``, an
    episode's ``meta.layout``): cup ``i`` starts over slot ``i``; each swap ``(a, b)`` exchanges
    the cups standing over slots ``a`` and ``b`` (``CupShuffle``). O(cups + swaps)."""
    slot_of = list(range(len(slots)))
    for a, b in swaps:
        at_a, at_b = slot_of.index(a), slot_of.index(b)
        slot_of[at_a], slot_of[at_b] = b, a
    xs = [float(slots[s][0]) for s in slot_of]
    order = np.argsort(xs, kind="stable")
    places = [0] * len(xs)
    for place, cup in enumerate(order):
        places[int(cup)] = place
    return places


def lifted_cup(reason: str, episode: CupEpisode) -> int | None:
    """The cup an outcome's ``reason`` says was lifted (None: no lift)."""
    for pattern in (WRONG, RIGHT):
        m = pattern.match(reason)
        if m is not None:
            color = m.group("color")
            if color not in episode.colors:
                raise CupChoiceError(
                    f"reason: colour {color!r} is not among the layout's {list(episode.colors)}"
                )
            return episode.colors.index(color)
    return None


def choice_table(record: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Per condition of one ``t2mem-eval`` record: prompted place x lifted place counts and shares."""
    meta = record.get("meta")
    if not isinstance(meta, dict):
        raise CupChoiceError("meta: expected the evaluation's meta object")
    task, difficulty = meta.get("task"), meta.get("difficulty")
    env_cls = TASKS.get(task) if isinstance(task, str) else None
    if env_cls is None or not issubclass(env_cls, CupGameTask):
        cups = sorted(n for n, c in TASKS.items() if issubclass(c, CupGameTask))
        raise CupChoiceError(f"meta.task: expected a cup task ({', '.join(cups)}), got {task!r}")
    if difficulty not in env_cls.difficulties:
        raise CupChoiceError(
            f"meta.difficulty: {task} has {', '.join(env_cls.difficulties)}, got {difficulty!r}"
        )
    outcomes = record.get("outcomes")
    if not isinstance(outcomes, list) or not outcomes:
        raise CupChoiceError("outcomes: expected a non-empty list of episode outcomes")
    n = env_cls.cup_counts[difficulty]
    tables: dict[str, dict[str, Any]] = {}
    for i, o in enumerate(outcomes):
        try:
            cond, seed, reason, success = o["condition"], int(o["seed"]), str(o["reason"]), bool(o["success"])
        except (KeyError, TypeError, ValueError) as e:
            raise CupChoiceError(
                f"outcomes[{i}]: expected condition, seed, reason and success ({e})"
            ) from None
        episode = env_cls.draw_cups(np.random.default_rng(seed), difficulty)
        places = settled_places(episode.layout.slots, episode.layout.swaps)
        try:
            cup = lifted_cup(reason, episode)
        except CupChoiceError as e:
            raise CupChoiceError(f"outcomes[{i}].{e}") from None
        if success != (cup == episode.target_cup):
            raise CupChoiceError(
                f"outcomes[{i}].success: {success} disagrees with its reason {reason!r} "
                f"on seed {seed}'s layout"
            )
        t = tables.setdefault(cond, {"counts": [[0] * (n + 1) for _ in range(n)], "episodes": 0})
        t["counts"][places[episode.target_cup]][n if cup is None else places[cup]] += 1
        t["episodes"] += 1
    for t in tables.values():
        counts = np.array(t["counts"])
        by_place = counts[:, :n].sum(axis=0)
        lifts, right = int(by_place.sum()), int(np.trace(counts[:, :n]))
        t.update(
            lifts=lifts,
            right=right,
            right_of_lifts=right / lifts if lifts else None,
            modal_place=int(np.argmax(by_place)) + 1 if lifts else None,
            modal_share=float(by_place.max() / lifts) if lifts else None,
        )
    return tables


def read_record(path: Path) -> dict[str, Any]:
    file = path / "eval.json" if path.is_dir() else path
    try:
        record = json.loads(file.read_text())
    except FileNotFoundError:
        raise CupChoiceError(f"EVAL: no evaluation record at {file}") from None
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CupChoiceError(f"EVAL: {file} is not a readable JSON evaluation record ({e})") from None
    if not isinstance(record, dict):
        raise CupChoiceError(f"EVAL: {file} holds {type(record).__name__}, expected an object")
    return record


def markdown(label: str, tables: dict[str, dict[str, Any]]) -> str:
    lines = [f"## {label}", ""]
    for cond, t in tables.items():
        n = len(t["counts"])
        share = "-" if t["lifts"] == 0 else f"{t['right']}/{t['lifts']} = {100 * t['right_of_lifts']:.0f}%"
        modal = (
            ""
            if t["lifts"] == 0
            else f"; place {t['modal_place']} lifted in {100 * t['modal_share']:.0f}% of lifts"
        )
        lines += [
            f"{cond}: {t['episodes']} episodes, {t['lifts']} lifts, the prompted cup in {share}{modal}",
            "",
            "| prompted cup's place | "
            + " | ".join(f"lifted place {p + 1}" for p in range(n))
            + " | no lift |",
            "|---|" + "---:|" * (n + 1),
        ]
        for p, row in enumerate(t["counts"]):
            lines.append(f"| {p + 1} | " + " | ".join(str(v) for v in row) + " |")
        lines.append("")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m t2mem_evaluation.cup_choice", description=__doc__.split("\n")[0]
    )
    p.add_argument("evals", nargs="+", type=Path, metavar="EVAL", help="a t2mem-eval eval.json or its folder")
    p.add_argument("--out", type=Path, help="write the tables as JSON here")
    args = p.parse_args(argv)
    results = {}
    try:
        for path in args.evals:
            results[str(path)] = choice_table(read_record(path))
    except CupChoiceError as e:
        print(f"cup_choice: {e}", file=sys.stderr)
        return 2
    print("places along x once the cups settled, 1 at the lowest x\n")
    for label, tables in results.items():
        print(markdown(label, tables))
    if args.out is not None:
        args.out.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
