"""The study's answers in SQLite (stdlib ``sqlite3``): one file per study, WAL mode, foreign keys
on, a schema version in ``PRAGMA user_version`` with ordered migrations, every answer committed
by itself, and UNIQUE(token, trial_id) so that a double click or a retried request never counts
twice. Taught in ``notebooks/07_user_study.ipynb``.

Why SQLite and not a server database: a study is small (the paper's: 700 pairs × 10 raters = 7 000
answers; a class: a few thousand), written by one web process at a few answers per second,
and read once at the end. SQLite in WAL mode serialises writers (each commit takes ~1 ms here)
and lets readers run beside them; the whole study is one file to copy, archive or send. A study
with thousands of concurrent raters across machines would want PostgreSQL; that is not this.

All SQL is parameterised (``?`` placeholders); no value is ever formatted into a statement.
"""
from __future__ import annotations

import csv
import hashlib
import hmac
import io
import json
import math
import re
import sqlite3
import threading
from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path

from .plan import StudyPlan
from .._io import atomic_write_bytes

__all__ = ["Store", "StoreError", "AnswerError", "SCHEMA_VERSION", "ANSWER_COLUMNS", "EVENT_TYPES", "check_shown_at",
           "check_events", "csv_safe"]

SCHEMA_VERSION = 1

# migrations[v] takes a database from version v to v + 1
MIGRATIONS = [
    """
    CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
    CREATE TABLE items (
        item_id TEXT PRIMARY KEY, source TEXT NOT NULL, clothing TEXT NOT NULL,
        file TEXT NOT NULL, meta TEXT NOT NULL DEFAULT '{}');
    CREATE TABLE trials (
        trial_id TEXT PRIMARY KEY,
        kind TEXT NOT NULL CHECK (kind IN ('practice', 'test', 'catch')),
        study_case TEXT NOT NULL,
        real_item TEXT NOT NULL REFERENCES items(item_id),
        fake_item TEXT NOT NULL REFERENCES items(item_id),
        clothing TEXT NOT NULL);
    CREATE TABLE raters (
        token TEXT PRIMARY KEY, rater_index INTEGER NOT NULL UNIQUE,
        first_seen TEXT, user_agent TEXT);
    CREATE TABLE assignments (
        token TEXT NOT NULL REFERENCES raters(token),
        position INTEGER NOT NULL,
        trial_id TEXT NOT NULL REFERENCES trials(trial_id),
        real_side TEXT NOT NULL CHECK (real_side IN ('left', 'right')),
        PRIMARY KEY (token, position),
        UNIQUE (token, trial_id));
    CREATE TABLE answers (
        answer_id INTEGER PRIMARY KEY,
        token TEXT NOT NULL,
        trial_id TEXT NOT NULL,
        position INTEGER NOT NULL,
        chosen_side TEXT NOT NULL CHECK (chosen_side IN ('left', 'right')),
        real_side TEXT NOT NULL CHECK (real_side IN ('left', 'right')),
        chose_real INTEGER NOT NULL CHECK (chose_real IN (0, 1)),
        response_ms REAL CHECK (response_ms IS NULL OR response_ms >= 0),
        exposure_ms REAL CHECK (exposure_ms IS NULL OR exposure_ms >= 0),
        blur_count INTEGER NOT NULL DEFAULT 0 CHECK (blur_count >= 0),
        events TEXT NOT NULL DEFAULT '[]',
        shown_at TEXT,
        answered_at TEXT NOT NULL,
        client TEXT NOT NULL DEFAULT 'web',
        UNIQUE (token, trial_id),
        FOREIGN KEY (token, trial_id) REFERENCES assignments(token, trial_id));
    CREATE INDEX answers_token ON answers(token);
    """,
]

ANSWER_COLUMNS = ["rater_index", "token", "position", "trial_id", "kind", "study_case", "clothing", "real_item",
                  "fake_item", "fake_source", "real_side", "chosen_side", "chose_real", "fooled", "response_ms",
                  "exposure_ms", "blur_count", "events", "shown_at", "answered_at", "client"]


class StoreError(RuntimeError):
    """A database that is not a study store, or of an unknown schema version."""


class AnswerError(ValueError):
    """An answer the store refuses; ``status`` is the HTTP status the web app answers with."""

    def __init__(self, message, status=400):
        super().__init__(message)
        self.status = status


def _now():
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds")


# ISO 8601 with a date, a time to the second, optional fraction and a zone (JavaScript's
# toISOString(), Python's isoformat()); ASCII digits only (re.ASCII: without it \d takes any
# Unicode digit) and the whole string (fullmatch: '$' would let a trailing newline through), so
# nothing stored can fail to encode and no exported cell can start with a formula character.
SHOWN_AT_RE = re.compile(r"\d{4}-\d{2}-\d{2}T\d{2}:\d{2}:\d{2}(\.\d{1,6})?(Z|[+-]\d{2}:\d{2})", re.ASCII)
EVENT_TYPES = ("blur", "focus", "hidden", "visible", "zoom")
MAX_EVENTS = 200


def check_shown_at(v):
    """``v`` if it is None or an ISO 8601 timestamp with a zone ('2026-01-01T00:00:00.000Z'); else AnswerError."""
    if v is None:
        return None
    if not isinstance(v, str) or not SHOWN_AT_RE.fullmatch(v):
        raise AnswerError("shown_at must be an ISO 8601 timestamp with a zone, e.g. '2026-01-01T12:00:00.000Z'", 400)
    try:
        datetime.fromisoformat(v)
    except ValueError:  # the shape is right but e.g. month 13
        raise AnswerError(f"shown_at {v!r} is not a valid date and time (ISO 8601 with a zone expected)", 400) from None
    return v


def _brief(v) -> str:
    """A value for an error message: short, and never a repr of a deep structure (which can
    itself overflow the stack)."""
    if v is None or isinstance(v, (bool, int, float, str)):
        r = repr(v)
        return r if len(r) <= 60 else r[:57] + "…"
    return f"a JSON {'array' if isinstance(v, (list, tuple)) else 'object' if isinstance(v, dict) else type(v).__name__}"


def _ms(v):
    return not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v) and 0 <= v < 1e9


def check_events(events) -> list:
    """The page's focus/visibility/zoom log, checked to its one flat shape: a list of at most
    200 objects {type: one of EVENT_TYPES, t: milliseconds in [0, 1e9), side: 'left'|'right'
    (optional)}. Anything else (nesting, other keys, other types) is an AnswerError: the log
    goes into the export verbatim, so it must be as harmless as the rest of the row."""
    if not isinstance(events, (list, tuple)) or len(events) > MAX_EVENTS:
        raise AnswerError(f"events must be a list of at most {MAX_EVENTS} entries", 400)
    out = []
    for k, e in enumerate(events):
        if not isinstance(e, dict) or not set(e) <= {"type", "t", "side"} or e.get("type") not in EVENT_TYPES \
                or not _ms(e.get("t")) or e.get("side", "left") not in ("left", "right"):
            raise AnswerError(f"events[{k}] must be {{type: one of {list(EVENT_TYPES)}, t: milliseconds ≥ 0, "
                              "side: 'left'|'right' (optional)}", 400)
        out.append({k2: e[k2] for k2 in ("type", "t", "side") if k2 in e})
    return out


# OWASP's CSV injection advice: a cell a spreadsheet would read as a formula (=, +, -, @) or
# whose leading tab/CR it would strip before doing so gets a leading apostrophe, which every
# spreadsheet shows as text. Numbers are left alone (the store's numbers are never negative).
FORMULA_START = ("=", "+", "-", "@", "\t", "\r")


def csv_safe(v):
    """A value as a spreadsheet-safe CSV cell (see FORMULA_START)."""
    if isinstance(v, str) and v.startswith(FORMULA_START):
        return "'" + v
    return v


class Store:
    """One study's database. Thread-safe: each thread gets its own connection."""

    def __init__(self, path):
        self.path = Path(path)
        if not self.path.exists():
            raise FileNotFoundError(f"no study database at {self.path}: create one with Store.create(path, plan) "
                                    "or `python -m cape_lite study make`")
        self._local = threading.local()
        with self._conn() as c:
            v = c.execute("PRAGMA user_version").fetchone()[0]
            if v > SCHEMA_VERSION:
                raise StoreError(f"{self.path} has schema version {v}; this cape_lite knows up to {SCHEMA_VERSION}")
            if v == 0 and not c.execute("SELECT 1 FROM sqlite_master WHERE name='meta'").fetchone():
                raise StoreError(f"{self.path} is not a cape_lite study database (no schema)")
        self.migrate()

    # -- connections -----------------------------------------------------------------
    def _connect(self):
        c = sqlite3.connect(self.path, timeout=30, isolation_level=None, check_same_thread=True)
        c.row_factory = sqlite3.Row
        c.execute("PRAGMA journal_mode=WAL")
        c.execute("PRAGMA synchronous=FULL")  # a committed answer survives a crash of the machine too
        c.execute("PRAGMA foreign_keys=ON")
        c.execute("PRAGMA busy_timeout=30000")
        return c

    @contextmanager
    def _conn(self):
        c = getattr(self._local, "conn", None)
        if c is None:
            c = self._local.conn = self._connect()
        yield c

    def close(self):
        c = getattr(self._local, "conn", None)
        if c is not None:
            c.close()
            self._local.conn = None

    @contextmanager
    def _tx(self):
        with self._conn() as c:
            c.execute("BEGIN IMMEDIATE")
            try:
                yield c
            except BaseException:
                c.execute("ROLLBACK")
                raise
            c.execute("COMMIT")

    def migrate(self):
        with self._conn() as c:
            v = c.execute("PRAGMA user_version").fetchone()[0]
            while v < SCHEMA_VERSION:
                c.execute("BEGIN IMMEDIATE")
                try:
                    for stmt in MIGRATIONS[v].split(";"):
                        if stmt.strip():
                            c.execute(stmt)
                    c.execute(f"PRAGMA user_version = {int(v) + 1}")  # PRAGMA takes no parameters; an int
                    c.execute("COMMIT")
                except BaseException:
                    c.execute("ROLLBACK")
                    raise
                v += 1

    # -- creation --------------------------------------------------------------------
    @staticmethod
    def create(path, plan: StudyPlan, admin_key: str | None = None, overwrite: bool = False) -> "Store":
        """A new database holding ``plan`` (items, trials, raters, assignments)."""
        import secrets
        path = Path(path)
        if path.exists():
            if not overwrite:
                raise FileExistsError(f"{path} exists: a study database is never overwritten by accident (overwrite=True)")
            for suffix in ("", "-wal", "-shm"):
                Path(str(path) + suffix).unlink(missing_ok=True)
        path.parent.mkdir(parents=True, exist_ok=True)
        c = sqlite3.connect(path, isolation_level=None)
        c.execute("PRAGMA journal_mode=WAL")
        c.close()
        s = Store.__new__(Store)
        s.path, s._local = path, threading.local()
        s.migrate()
        with s._tx() as c:
            meta = {"name": plan.name, "seed": str(plan.seed), "plan_hash": plan.order_hash(), "created_at": _now(),
                    "admin_key": admin_key or secrets.token_urlsafe(18), "plan": plan.to_json(),
                    # keys the raters' opaque trial and image ids (public_ids): never sent to a browser
                    "id_key": secrets.token_hex(32)}
            c.executemany("INSERT INTO meta(key, value) VALUES (?, ?)", list(meta.items()))
            c.executemany("INSERT INTO items VALUES (?, ?, ?, ?, ?)",
                          [(i.item_id, i.source, i.clothing, i.file, json.dumps(i.meta)) for i in plan.items.values()])
            c.executemany("INSERT INTO trials VALUES (?, ?, ?, ?, ?, ?)",
                          [(t.trial_id, t.kind, t.case, t.real, t.fake, t.clothing) for t in plan.trials.values()])
            for j, (tok, order) in enumerate(plan.raters.items()):
                c.execute("INSERT INTO raters(token, rater_index) VALUES (?, ?)", (tok, j))
                c.executemany("INSERT INTO assignments VALUES (?, ?, ?, ?)",
                              [(tok, p, tid, side) for p, (tid, side) in enumerate(order)])
        return Store(path)

    # -- reading ---------------------------------------------------------------------
    def meta(self, key):
        with self._conn() as c:
            r = c.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return None if r is None else r[0]

    def plan(self) -> StudyPlan:
        return StudyPlan.from_dict(json.loads(self.meta("plan")))

    def is_rater(self, token) -> bool:
        if not isinstance(token, str):
            return False
        with self._conn() as c:
            return c.execute("SELECT 1 FROM raters WHERE token = ?", (token,)).fetchone() is not None

    def public_ids(self, token) -> dict:
        """What a rater's browser may see instead of the study's own names: per rater, an opaque
        id for each trial and for each of its two images, 16 hex digits of an HMAC keyed by the
        study's secret ``id_key`` (older studies: their admin key). The same trial gets unrelated
        ids for two raters, and a catch trial's id looks like any other. Returns dict(trial={id:
        trial_id}, image={id: (trial_id, side)}, of={trial_id: (id, left id, right id)});
        None for an unknown token. Cached: a rater's assignments never change."""
        cache = self.__dict__.setdefault("_ids", {})
        if token in cache:
            return cache[token]
        if not self.is_rater(token):
            return None
        key = (self.meta("id_key") or "admin:" + self.meta("admin_key")).encode()

        def h(*parts):
            return hmac.new(key, "\x00".join(parts).encode(), hashlib.sha256).hexdigest()[:16]
        out = {"trial": {}, "image": {}, "of": {}}
        with self._conn() as c:
            for (tid,) in c.execute("SELECT trial_id FROM assignments WHERE token = ? ORDER BY position", (token,)):
                ids = (h("trial", token, tid), h("image", token, tid, "left"), h("image", token, tid, "right"))
                out["trial"][ids[0]] = tid
                out["image"][ids[1]], out["image"][ids[2]] = (tid, "left"), (tid, "right")
                out["of"][tid] = ids
        cache[token] = out
        return out

    def tokens(self) -> list:
        with self._conn() as c:
            return [r[0] for r in c.execute("SELECT token FROM raters ORDER BY rater_index")]

    def assignment(self, token, trial_id):
        """(position, real_side, kind, real file, fake file) of a rater's own trial, or None."""
        with self._conn() as c:
            return c.execute(
                "SELECT a.position, a.real_side, t.kind, ri.file AS real_file, fi.file AS fake_file FROM assignments a "
                "JOIN trials t ON t.trial_id = a.trial_id JOIN items ri ON ri.item_id = t.real_item "
                "JOIN items fi ON fi.item_id = t.fake_item WHERE a.token = ? AND a.trial_id = ?",
                (token, trial_id)).fetchone()

    def next_trial(self, token):
        """The rater's first unanswered trial: dict(position, trial_id, kind, n_total, n_done), or
        dict(done=True, …) when all are answered. None for an unknown token."""
        with self._conn() as c:
            if c.execute("SELECT 1 FROM raters WHERE token = ?", (token,)).fetchone() is None:
                return None
            n_total = c.execute("SELECT COUNT(*) FROM assignments WHERE token = ?", (token,)).fetchone()[0]
            n_done = c.execute("SELECT COUNT(*) FROM answers WHERE token = ?", (token,)).fetchone()[0]
            r = c.execute("SELECT a.position, a.trial_id, t.kind FROM assignments a JOIN trials t ON t.trial_id = a.trial_id "
                          "WHERE a.token = ? AND NOT EXISTS (SELECT 1 FROM answers s WHERE s.token = a.token "
                          "AND s.trial_id = a.trial_id) ORDER BY a.position LIMIT 1", (token,)).fetchone()
        if r is None:
            return {"done": True, "n_total": n_total, "n_done": n_done}
        return {"done": False, "position": r["position"], "trial_id": r["trial_id"], "kind": r["kind"],
                "n_total": n_total, "n_done": n_done}

    # -- writing ---------------------------------------------------------------------
    def record(self, token, trial_id, chosen_side, response_ms=None, exposure_ms=None, blur_count=0, events=(),
               shown_at=None, client="web") -> dict:
        """Store one answer, committed before returning. Returns dict(chose_real, position,
        duplicate). The same answer sent twice is stored once (``duplicate=True`` the second time);
        a different answer to an answered trial raises AnswerError(status 409). Unknown token →
        403, a trial not in this rater's plan → 404, bad values → 400."""
        if not isinstance(token, str) or not self.is_rater(token):
            raise AnswerError("unknown rater token", 403)
        if not isinstance(trial_id, str):
            raise AnswerError("trial_id must be a string", 400)
        if chosen_side not in ("left", "right"):
            raise AnswerError(f"choice must be 'left' or 'right', got {_brief(chosen_side)}", 400)
        for name, v in (("response_ms", response_ms), ("exposure_ms", exposure_ms)):
            if v is not None and not _ms(v):
                raise AnswerError(f"{name} must be a number of milliseconds in [0, 1e9), got {_brief(v)}", 400)
        if isinstance(blur_count, bool) or not isinstance(blur_count, int) or not 0 <= blur_count < 1_000_000:
            raise AnswerError(f"blur_count must be a non-negative integer, got {_brief(blur_count)}", 400)
        ev = json.dumps(check_events(events))
        if len(ev) > 8000:
            raise AnswerError("events too large (at most 8000 characters of JSON)", 413)
        check_shown_at(shown_at)
        with self._tx() as c:
            a = c.execute("SELECT position, real_side FROM assignments WHERE token = ? AND trial_id = ?",
                          (token, trial_id)).fetchone()
            if a is None:
                raise AnswerError(f"trial {trial_id!r} is not in this rater's plan", 404)
            old = c.execute("SELECT chosen_side, chose_real FROM answers WHERE token = ? AND trial_id = ?",
                            (token, trial_id)).fetchone()
            if old is not None:
                if old["chosen_side"] != chosen_side:
                    raise AnswerError(f"This pair was already answered '{old['chosen_side']}' (in another tab or "
                                      "window?); the first answer counts and cannot be changed.", 409)
                return {"chose_real": bool(old["chose_real"]), "position": a["position"], "duplicate": True}
            chose_real = int(chosen_side == a["real_side"])
            c.execute("INSERT INTO answers(token, trial_id, position, chosen_side, real_side, chose_real, response_ms, "
                      "exposure_ms, blur_count, events, shown_at, answered_at, client) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?)",
                      (token, trial_id, a["position"], chosen_side, a["real_side"], chose_real, response_ms, exposure_ms,
                       blur_count, ev, shown_at, _now(), client))
            c.execute("UPDATE raters SET first_seen = COALESCE(first_seen, ?) WHERE token = ?", (_now(), token))
        return {"chose_real": bool(chose_real), "position": a["position"], "duplicate": False}

    def seen(self, token, user_agent=None):
        with self._tx() as c:
            c.execute("UPDATE raters SET first_seen = COALESCE(first_seen, ?), user_agent = COALESCE(user_agent, ?) "
                      "WHERE token = ?", (_now(), (user_agent or "")[:200], token))

    # -- analysis --------------------------------------------------------------------
    def answers(self, token=None) -> list:
        """Every answer joined with its trial (dicts with ANSWER_COLUMNS), or one rater's."""
        q = ("SELECT r.rater_index, s.token, s.position, s.trial_id, t.kind, t.study_case, t.clothing, t.real_item, "
             "t.fake_item, fi.source AS fake_source, s.real_side, s.chosen_side, s.chose_real, 1 - s.chose_real AS fooled, "
             "s.response_ms, s.exposure_ms, s.blur_count, s.events, s.shown_at, s.answered_at, s.client FROM answers s "
             "JOIN raters r ON r.token = s.token JOIN trials t ON t.trial_id = s.trial_id "
             "JOIN items fi ON fi.item_id = t.fake_item")
        args = ()
        if token is not None:
            q, args = q + " WHERE s.token = ?", (token,)
        with self._conn() as c:
            return [dict(r) for r in c.execute(q + " ORDER BY r.rater_index, s.position", args)]

    def progress(self) -> list:
        """Per rater: rater_index, n_done, n_total, last answer time (no tokens: safe to show)."""
        with self._conn() as c:
            return [dict(r) for r in c.execute(
                "SELECT r.rater_index, (SELECT COUNT(*) FROM answers s WHERE s.token = r.token) AS n_done, "
                "(SELECT COUNT(*) FROM assignments a WHERE a.token = r.token) AS n_total, "
                "(SELECT MAX(answered_at) FROM answers s WHERE s.token = r.token) AS last_answer "
                "FROM raters r ORDER BY r.rater_index")]

    def count(self) -> int:
        with self._conn() as c:
            return c.execute("SELECT COUNT(*) FROM answers").fetchone()[0]

    def export_csv(self, path=None, with_tokens: bool = False) -> str:
        """All answers as CSV (tokens left out unless ``with_tokens``: the rater index identifies a
        rater in the analysis). Text cells that a spreadsheet would run as a formula are
        neutralised (:func:`csv_safe`). Written atomically to ``path`` if given; returns the text."""
        cols = [c for c in ANSWER_COLUMNS if with_tokens or c != "token"]
        buf = io.StringIO()
        # every text cell quoted: QUOTE_MINIMAL leaves a lone CR unquoted when lines end in LF, and
        # a reader then splits the row there
        w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore", lineterminator="\n", quoting=csv.QUOTE_NONNUMERIC)
        w.writeheader()
        for r in self.answers():
            w.writerow({k: csv_safe(v) for k, v in r.items()})
        text = buf.getvalue()
        if path is not None:
            atomic_write_bytes(path, text.encode())
        return text
