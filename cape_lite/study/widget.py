"""An in-notebook rater (ipywidgets) for a quick classroom run: the same pairs, order and
store as the web app (answers marked client='notebook'). Taught in ``notebooks/07_user_study.ipynb``.

    rater = NotebookRater("study_dir", token)
    rater.widget        # show it in a cell; click "Left is real" / "Right is real"
"""
from __future__ import annotations

import time
from datetime import datetime, timezone
from pathlib import Path

from .app import RENDERS, STUDY_DB
from .store import Store
from ..viz import side_by_side

__all__ = ["NotebookRater"]


class NotebookRater:
    """One rater's session in a notebook. ``choose('left'|'right')`` is what the buttons call."""

    def __init__(self, study_dir, token, store: Store | None = None):
        import ipywidgets as w
        self.dir = Path(study_dir)
        self.store = store or Store(self.dir / STUDY_DB)
        if not self.store.is_rater(token):
            raise ValueError("unknown rater token (see the study's plan.json or `study make` output)")
        self.token = token
        self.left, self.right = (w.Image(format="png", layout=w.Layout(max_height="420px")) for _ in range(2))
        self.b_left = w.Button(description="Left is real")
        self.b_right = w.Button(description="Right is real")
        self.b_left.on_click(lambda _: self.choose("left"))
        self.b_right.on_click(lambda _: self.choose("right"))
        self.status = w.HTML()
        self.widget = w.VBox([self.status, w.HBox([w.VBox([self.left, self.b_left]), w.VBox([self.right, self.b_right])])])
        self.current = None
        self._show()

    def _show(self):
        n = self.store.next_trial(self.token)
        self.current = None if n["done"] else n
        if n["done"]:
            self.status.value = f"<b>Done</b>: {n['n_done']} answers stored."
            self.b_left.disabled = self.b_right.disabled = True
            return
        a = self.store.assignment(self.token, n["trial_id"])
        files = {a["real_side"]: a["real_file"], ("right" if a["real_side"] == "left" else "left"): a["fake_file"]}
        self.left.value = (self.dir / RENDERS / files["left"]).read_bytes()
        self.right.value = (self.dir / RENDERS / files["right"]).read_bytes()
        self.status.value = f"Pair {n['n_done'] + 1} of {n['n_total']}" + (" (practice)" if n["kind"] == "practice" else "")
        self._t0, self._shown = time.perf_counter(), datetime.now(timezone.utc).isoformat(timespec="milliseconds")

    def picture(self):
        """The pair on screen as one static picture (left | right): what a saved notebook shows,
        since a widget's state does not survive saving."""
        import io
        from PIL import Image
        return side_by_side([Image.open(io.BytesIO(im.value)).convert("RGB") for im in (self.left, self.right)])

    def choose(self, side: str) -> dict:
        """Record the choice for the pair on screen and show the next; returns the store's reply
        (with ``feedback`` on practice pairs)."""
        if self.current is None:
            raise RuntimeError("this rater has answered every pair")
        ms = 1000 * (time.perf_counter() - self._t0)
        res = self.store.record(self.token, self.current["trial_id"], side, response_ms=ms, exposure_ms=ms,
                                shown_at=self._shown, client="notebook")
        if self.current["kind"] == "practice":
            res["feedback"] = res["chose_real"]
        self._show()
        return res
