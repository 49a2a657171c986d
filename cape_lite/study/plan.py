"""Trial plans for a 2AFC real-vs-fake study (CAPE Sec. 5.2, after pix2pix's AMT protocol).
Taught in ``notebooks/07_user_study.ipynb``.

A plan is pure data: the items (one image each: a real frame or a generated sample), the trials
(a real and a fake item shown side by side) and, per rater, the order of their trials and the
side on which the real one is shown. Everything but the rater tokens follows from ``seed``:
rater j's order and sides depend only on (seed, j), so a plan can be rebuilt and audited.

Trial kinds: ``practice`` (first, the same for every rater, with feedback, not analysed),
``test`` (the study: test case ``varied_pose`` or ``a_pose``) and ``catch`` (an obviously broken
fake mixed among the test trials, to find raters who do not look).
"""
from __future__ import annotations

import hashlib
import json
import re
import secrets
from dataclasses import asdict, dataclass, field

import numpy as np

__all__ = ["Item", "Trial", "StudyPlan", "make_plan", "PlanError", "KINDS", "CASES", "TOKEN_RE", "ID_RE"]

KINDS = ("practice", "test", "catch")
CASES = ("varied_pose", "a_pose", "practice", "catch")
TOKEN_RE = re.compile(r"^[A-Za-z0-9_-]{8,64}$")
ID_RE = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
PLAN_VERSION = 1


class PlanError(ValueError):
    """A plan that cannot be built or read (names what was expected)."""


@dataclass(frozen=True)
class Item:
    """One image of the study. ``source``: 'real' or the name of the generator ('cape', 'pca',
    'catch', …); ``file``: the PNG's name in the study's render folder (a content hash);
    ``meta``: free provenance (frame index, seed, temperature)."""

    item_id: str
    source: str
    clothing: str
    file: str = ""
    meta: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Trial:
    """A real and a fake item shown at once. ``kind`` in KINDS, ``case`` in CASES."""

    trial_id: str
    kind: str
    case: str
    real: str
    fake: str
    clothing: str


@dataclass
class StudyPlan:
    """Items, trials and each rater's order: ``raters[token]`` = [(trial_id, real_side), …] with
    real_side 'left' or 'right', practice trials first."""

    name: str
    seed: int
    items: dict
    trials: dict
    raters: dict

    def __post_init__(self):
        for t in self.trials.values():
            if t.kind not in KINDS or t.case not in CASES:
                raise PlanError(f"trial {t.trial_id}: kind must be one of {KINDS} and case one of {CASES}, got {t.kind!r}/{t.case!r}")
            for it in (t.real, t.fake):
                if it not in self.items:
                    raise PlanError(f"trial {t.trial_id} names item {it!r}, which is not in the plan's items")
            if self.items[t.real].source != "real":
                raise PlanError(f"trial {t.trial_id}: its real item {t.real!r} has source {self.items[t.real].source!r}, expected 'real'")
        for tok, order in self.raters.items():
            if not TOKEN_RE.match(tok):
                raise PlanError(f"rater token {tok!r} must be 8-64 characters of A-Z a-z 0-9 _ -")
            ids = [t for t, _ in order]
            if len(set(ids)) != len(ids):
                raise PlanError(f"rater {tok} has a trial twice")
            for tid, side in order:
                if tid not in self.trials or side not in ("left", "right"):
                    raise PlanError(f"rater {tok}: ({tid!r}, {side!r}) is not a (known trial, 'left'|'right')")

    def to_dict(self) -> dict:
        return {"format": "cape_lite.study.plan", "version": PLAN_VERSION, "name": self.name, "seed": self.seed,
                "items": [asdict(i) for i in self.items.values()], "trials": [asdict(t) for t in self.trials.values()],
                # a list, not a dict: the raters' order (their index) survives sort_keys
                "raters": [[k, [list(x) for x in v]] for k, v in self.raters.items()]}

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1, sort_keys=True)

    @staticmethod
    def from_dict(d: dict) -> "StudyPlan":
        if d.get("format") != "cape_lite.study.plan" or d.get("version") != PLAN_VERSION:
            raise PlanError(f"not a study plan of version {PLAN_VERSION}: format={d.get('format')!r} version={d.get('version')!r}")
        items = {i["item_id"]: Item(**i) for i in d["items"]}
        trials = {t["trial_id"]: Trial(**t) for t in d["trials"]}
        return StudyPlan(d["name"], int(d["seed"]), items, trials, {k: [tuple(x) for x in v] for k, v in d["raters"]})

    def order_hash(self) -> str:
        """sha256 of everything but the tokens (items, trials, orders in rater order): equal for two
        plans made with the same inputs and seed."""
        d = self.to_dict()
        d["raters"] = [v for _, v in d["raters"]]
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()

    def n_answers(self) -> int:
        return sum(len(v) for v in self.raters.values())


def _token() -> str:
    """A fresh random rater token that does not start with '-' (a spreadsheet would read
    '-abc…' in an export with tokens as a formula and the apostrophe that neutralises it would
    change the token)."""
    while True:
        t = secrets.token_urlsafe(12)
        if not t.startswith("-"):
            return t


def make_plan(items, pairs, n_raters: int | None = None, raters_per_pair: int = 10, trials_per_rater: int | None = None,
              practice=(), catch=(), seed: int = 0, name: str = "study", tokens=None, balanced: bool = False) -> StudyPlan:
    """Build a plan.

    items: Items; pairs: the test trials as dicts (real, fake, clothing, case) or Trials;
    practice / catch: the same for practice and catch trials. Each test pair is seen by at least
    ``raters_per_pair`` raters: the pairs are shuffled once and rater j gets the window of
    ``trials_per_rater`` consecutive pairs (default all) starting at j·trials_per_rater on that
    circle, so with n_raters·k = pairs·raters_per_pair every pair is seen exactly
    raters_per_pair times. ``n_raters`` defaults to the fewest that reach raters_per_pair.
    Every rater gets all practice trials first (shuffled), then their test and all catch trials
    shuffled together; the real image's side is drawn per rater and trial. ``tokens``: rater
    tokens (default: fresh random ones from ``secrets``, never from the seed: a token is a
    rater's only identity and must not be guessable). ``balanced``: refuse a rater count with
    which some pairs would be seen more often than others (n_raters · k not a multiple of the
    pairs)."""
    items = {i.item_id: i for i in items}

    def trials_of(rows, kind, prefix):
        out = []
        for k, r in enumerate(rows):
            if isinstance(r, Trial):
                out.append(r)
            else:
                out.append(Trial(r.get("trial_id", f"{prefix}{k:04d}"), kind, r.get("case", kind if kind != "test" else "varied_pose"),
                                 r["real"], r["fake"], r["clothing"]))
        return out

    test = trials_of(pairs, "test", "t")
    prac = trials_of(practice, "practice", "p")
    cat = trials_of(catch, "catch", "c")
    if not test:
        raise PlanError("a study needs at least one test pair")
    if raters_per_pair < 1:
        raise PlanError(f"raters_per_pair must be ≥ 1, got {raters_per_pair}")
    n = len(test)
    k = n if trials_per_rater is None else int(trials_per_rater)
    if not 1 <= k <= n:
        raise PlanError(f"trials_per_rater must be in 1..{n} (the number of test pairs), got {trials_per_rater}")
    need = -(-n * raters_per_pair // k)
    if n_raters is None:  # the fewest that cover every pair, or one per given token
        n_raters = need if tokens is None else len(list(tokens))
    n_raters = int(n_raters)
    if n_raters < need:
        raise PlanError(f"{n} pairs × {raters_per_pair} raters each at {k} trials per rater need ≥ {need} raters, got {n_raters}")
    if balanced and (n_raters * k) % n:
        raise PlanError(f"{n_raters} raters × {k} trials each do not see the {n} pairs equally often "
                        f"(n_raters · trials per rater must be a multiple of {n})")
    rng = np.random.default_rng(seed)
    circle = [test[i] for i in rng.permutation(n)]
    if tokens is None:
        tokens = [_token() for _ in range(n_raters)]
    tokens = list(tokens)
    if len(tokens) != n_raters or len(set(tokens)) != n_raters:
        raise PlanError(f"need {n_raters} distinct tokens, got {len(tokens)} ({len(set(tokens))} distinct)")
    raters = {}
    for j, tok in enumerate(tokens):
        r = np.random.default_rng([seed, j + 1])
        mine = [circle[(j * k + i) % n] for i in range(k)] + cat
        order = [prac[i] for i in r.permutation(len(prac))] + [mine[i] for i in r.permutation(len(mine))]
        sides = r.integers(0, 2, size=len(order))
        raters[tok] = [(t.trial_id, "left" if s == 0 else "right") for t, s in zip(order, sides)]
    trials = {t.trial_id: t for t in prac + test + cat}
    if len(trials) != len(prac) + len(test) + len(cat):
        raise PlanError("trial ids must be unique across practice, test and catch trials")
    return StudyPlan(name, int(seed), items, trials, raters)
