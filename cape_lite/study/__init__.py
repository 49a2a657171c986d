"""Chapter 07: the real-vs-fake 2AFC user study (CAPE Sec. 5.2). Taught in
``notebooks/07_user_study.ipynb``.

- :mod:`.plan` — seeded trial plans (practice, test cases 1 and 2, catch trials; per-rater order and sides)
- :mod:`.build` — matched real/fake fields, the study renders (one camera, light, grey material; cached by hash), ``make_study``
- :mod:`.store` — the answers in SQLite (WAL, foreign keys, schema version, UNIQUE(rater, trial))
- :mod:`.app` — the rater web app (Flask + waitress): ``python -m cape_lite study serve``; nothing it sends a rater carries a label
- :mod:`.cli` — the study's command line (``make | serve | links | export | analyse``, each with its own ``--help``)
- :mod:`.stats` — fooling rate (paper), two-level bootstrap, crossed mixed model, exclusion, power
- :mod:`.judge` — an automated judge on displacement fields and simulated raters
- :mod:`.widget` — an in-notebook rater (ipywidgets) writing to the same store
"""
from .plan import CASES, KINDS, Item, PlanError, StudyPlan, Trial, make_plan
from .store import AnswerError, SCHEMA_VERSION, Store, StoreError
from .stats import (
    bootstrap_ci, exclude_by_catch, fooling_rate, mixed_model, plot_study, raters_needed, rates_by, side_bias,
    summary)
from .build import (
    RenderSettings, StudyFields, catch_field, catch_garment_field, fake_codes, generator_data, heldout_frames, make_study, normal_sampler,
    pair_fields, study_size,
    pair_colours, render_study_image, study_camera)
from .widget import NotebookRater
from .judge import DisplacementJudge, judge_models, judge_table, run_judge, sample_generator, simulate_answers, two_afc

__all__ = ["CASES", "KINDS", "Item", "PlanError", "StudyPlan", "Trial", "make_plan", "AnswerError", "SCHEMA_VERSION",
           "Store", "StoreError", "bootstrap_ci", "exclude_by_catch", "fooling_rate", "mixed_model", "plot_study",
           "raters_needed", "rates_by", "side_bias", "summary", "RenderSettings", "StudyFields", "catch_field", "catch_garment_field", "normal_sampler", "fake_codes", "study_size",
           "generator_data", "heldout_frames", "make_study", "pair_fields", "pair_colours", "render_study_image", "study_camera", "DisplacementJudge",
           "judge_table", "sample_generator", "simulate_answers", "two_afc", "judge_models", "run_judge", "NotebookRater", "create_app", "serve"]


def create_app(study_dir, admin_key=None):
    """The Flask rater app (see :mod:`.app`; imported lazily: Flask is needed only to serve)."""
    from .app import create_app as _c
    return _c(study_dir, admin_key)


def serve(study_dir, host="127.0.0.1", port=8050, threads=8, connection_limit=None, channel_timeout=30.0):
    """Serve the study with waitress (see :func:`.app.serve` and :func:`.app.serve_limits`)."""
    from .app import serve as _s
    return _s(study_dir, host, port, threads, connection_limit, channel_timeout)
