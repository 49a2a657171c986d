"""Statistics of a 2AFC real-vs-fake study. Taught in ``notebooks/07_user_study.ipynb``.

``answers``: a pandas DataFrame (or a list of dicts, e.g. ``Store.answers()``) with at least the
columns rater_index, trial_id, kind, study_case, clothing, fake_source, real_side, chosen_side
and fooled (1 when the rater chose the fake as real).

- :func:`fooling_rate`: as the paper reports it (CAPE Sec. 5.2): mean ± std over raters of each
  rater's fooling rate on test trials.
- :func:`bootstrap_ci`: pix2pix's two-level bootstrap (resample raters, then each resampled
  rater's trials) for a confidence interval of the pooled rate.
- :func:`mixed_model`: a logistic model with crossed random effects of rater and item
  (statsmodels' ``BinomialBayesMixedGLM``, variational Bayes), its intercept tested against 0
  (= 50 % fooling).
- :func:`exclude_by_catch`, :func:`rates_by`, :func:`side_bias`, :func:`raters_needed`.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["as_frame", "test_trials", "exclude_by_catch", "exclusion_counts", "ExclusionError", "fooling_rate", "bootstrap_ci", "mixed_model", "rates_by",
           "side_bias", "raters_needed", "summary", "plot_study"]


def as_frame(answers):
    import pandas as pd
    df = answers if isinstance(answers, pd.DataFrame) else pd.DataFrame(list(answers))
    need = {"rater_index", "trial_id", "kind", "fooled"}
    missing = need - set(df.columns)
    if missing:
        raise ValueError(f"answers lack the columns {sorted(missing)} (expected Store.answers() rows)")
    return df


def test_trials(answers):
    df = as_frame(answers)
    return df[df["kind"] == "test"]


def exclude_by_catch(answers, max_fooled: float = 0.0):
    """(kept answers, excluded rater indices): a rater fooled on more than ``max_fooled`` of
    their catch trials (a fraction; 0 = any) did not look, and all their answers go."""
    df = as_frame(answers)
    c = df[df["kind"] == "catch"].groupby("rater_index")["fooled"].mean()
    bad = sorted(int(r) for r in c[c > max_fooled + 1e-12].index)
    return df[~df["rater_index"].isin(bad)], bad


def fooling_rate(answers) -> dict:
    """The paper's number: each rater's fooling rate on test trials, then mean and std (ddof=1)
    over raters; also the pooled rate and the counts."""
    df = test_trials(answers)
    if df.empty:
        raise ValueError("no test-trial answers to compute a fooling rate from")
    per = df.groupby("rater_index")["fooled"].mean()
    return {"mean": float(per.mean()), "std": float(per.std(ddof=1)) if len(per) > 1 else float("nan"),
            "pooled": float(df["fooled"].mean()), "n_raters": int(len(per)), "n_answers": int(len(df))}


def bootstrap_ci(answers, n_boot: int = 1000, level: float = 0.95, seed: int = 0) -> dict:
    """pix2pix's bootstrap: draw raters with replacement, then for each drawn rater draw their
    test trials with replacement; the pooled fooling rate of each replicate → percentile CI."""
    df = test_trials(answers)
    if df.empty:
        raise ValueError("no test-trial answers to bootstrap")
    groups = [g["fooled"].to_numpy(dtype=float) for _, g in df.groupby("rater_index")]
    rng = np.random.default_rng(seed)
    reps = np.empty(n_boot)
    for b in range(n_boot):
        pick = rng.integers(0, len(groups), len(groups))
        s = n = 0.0
        for i in pick:
            g = groups[i]
            s += g[rng.integers(0, len(g), len(g))].sum()
            n += len(g)
        reps[b] = s / n
    a = (1 - level) / 2
    return {"rate": float(df["fooled"].mean()), "lo": float(np.quantile(reps, a)), "hi": float(np.quantile(reps, 1 - a)),
            "level": level, "n_boot": n_boot}


def mixed_model(answers, item: str = "fake_item", seed: int = 0) -> dict:
    """logit P(fooled) = b0 + u_rater + v_item with u ~ N(0, σ_r²), v ~ N(0, σ_i²) crossed
    (``BinomialBayesMixedGLM.fit_vb``). Returns the fooling rate at the average rater and item
    (expit b0) with a 95 % interval from b0's posterior sd, the z of b0 against 0 (50 %) with its
    two-sided p, and the random-effect sds on the logit scale."""
    from scipy.special import expit
    from scipy.stats import norm
    from statsmodels.genmod.bayes_mixed_glm import BinomialBayesMixedGLM
    df = test_trials(answers)
    if item not in df.columns:
        raise ValueError(f"answers have no column {item!r} for the item effect")
    y = df["fooled"].to_numpy(dtype=float)
    X = np.ones((len(df), 1))
    # category codes are int8 for < 128 levels: widen before adding counts
    r_codes = df["rater_index"].astype("category").cat.codes.to_numpy().astype(np.int64)
    i_codes = df[item].astype("category").cat.codes.to_numpy().astype(np.int64)
    nr, ni = int(r_codes.max()) + 1, int(i_codes.max()) + 1
    Z = np.zeros((len(df), nr + ni))
    Z[np.arange(len(df)), r_codes] = 1
    Z[np.arange(len(df)), nr + i_codes] = 1
    ident = np.r_[np.zeros(nr, int), np.ones(ni, int)]
    np.random.seed(seed)
    m = BinomialBayesMixedGLM(y, X, Z, ident, vcp_p=1.0, fe_p=2.0)
    r = m.fit_vb()
    b0, sd = float(r.fe_mean[0]), float(r.fe_sd[0])
    z = b0 / sd
    return {"rate": float(expit(b0)), "lo": float(expit(b0 - 1.96 * sd)), "hi": float(expit(b0 + 1.96 * sd)),
            "logit": b0, "logit_sd": sd, "z": float(z), "p": float(2 * norm.sf(abs(z))),
            "rater_sd": float(np.exp(r.vcp_mean[0])), "item_sd": float(np.exp(r.vcp_mean[1]))}


def rates_by(answers, column: str) -> "object":
    """Fooling rate per value of ``column`` (e.g. 'clothing', 'trial_id', 'study_case'):
    a DataFrame with n, rate and a Wilson 95 % interval (raters pooled)."""
    import pandas as pd
    df = test_trials(answers)
    rows = []
    for key, g in df.groupby(column):
        k, n = int(g["fooled"].sum()), len(g)
        lo, hi = _wilson(k, n)
        rows.append({column: key, "n": n, "rate": k / n, "lo": lo, "hi": hi})
    return pd.DataFrame(rows)


def _wilson(k, n, z=1.96):
    if n == 0:
        return float("nan"), float("nan")
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return c - h, c + h


def side_bias(answers) -> dict:
    """How often raters pick the left image, and the error rate when the real image is on the
    left vs on the right. In 2AFC "the fake judged real" and "the real judged fake" are one
    event, so HYPE's separate real and fake error rates collapse into one; what can still differ
    is the side: a rater who favours one side errs more when the real image is on the other."""
    df = test_trials(answers)
    left = float((df["chosen_side"] == "left").mean())
    by = df.groupby("real_side")["fooled"].mean().to_dict()
    return {"chose_left": left, "fooled_real_left": float(by.get("left", float("nan"))),
            "fooled_real_right": float(by.get("right", float("nan")))}


def raters_needed(rate: float = 0.35, null: float = 0.5, trials_per_rater: int = 40, between_sd: float = 0.157,
                  alpha: float = 0.05, power: float = 0.8) -> int:
    """Raters for a one-sample t-test on per-rater fooling rates to tell ``rate`` from ``null``
    at two-sided ``alpha`` with ``power``. Per-rater rates vary by the between-rater sd plus the
    binomial noise of ``trials_per_rater`` trials: σ² = between_sd² + p(1 − p)/k. The defaults
    are the paper's test case 1 (35.1 ± 15.7 %; that sd already holds the binomial part, so
    this slightly overestimates)."""
    from statsmodels.stats.power import TTestPower
    sigma = math.sqrt(between_sd ** 2 + rate * (1 - rate) / trials_per_rater)
    n = TTestPower().solve_power(effect_size=abs(rate - null) / sigma, alpha=alpha, power=power, alternative="two-sided")
    return int(math.ceil(n))


class ExclusionError(ValueError):
    """Every rater with test answers was excluded: the message names the rule and the counts."""


def exclusion_counts(answers, max_fooled: float = 0.0) -> dict:
    """What :func:`exclude_by_catch` does, in counts: raters, excluded raters, test answers
    before and set aside, the rule."""
    df = as_frame(answers)
    kept, bad = exclude_by_catch(df, max_fooled)
    t = df[df["kind"] == "test"]
    return {"raters": int(df["rater_index"].nunique()), "excluded_raters": len(bad), "max_fooled": float(max_fooled),
            "test_answers": int(len(t)), "excluded_test_answers": int(t["rater_index"].isin(bad).sum()),
            "rule": f"a rater fooled on more than {max_fooled:.0%} of their catch trials is excluded with all their answers"}


def summary(answers, max_catch_fooled: float = 0.0, n_boot: int = 1000, seed: int = 0, mixed: bool = True) -> dict:
    """Everything at once: exclusion, the paper's rate, the bootstrap CI, the mixed model, per
    clothing type and per test case. Raises :class:`ExclusionError` (naming the rule and the
    counts) when answers exist but every rater with test answers is excluded."""
    if answers is None or len(answers) == 0:
        raise ValueError("no answers yet: nothing to analyse")
    df = as_frame(answers)
    kept, bad = exclude_by_catch(df, max_catch_fooled)
    ex = exclusion_counts(df, max_catch_fooled)
    if ex["test_answers"] and test_trials(kept).empty:
        raise ExclusionError(
            f"all {ex['test_answers']} test answers come from excluded raters: {ex['excluded_raters']} of {ex['raters']} raters "
            f"were fooled on more than {max_catch_fooled:.0%} of their catch trials (the rule: {ex['rule']}); "
            f"raise --max-catch-fooled (e.g. 0.5) to keep raters who missed some catch trials")
    out = {"excluded_raters": bad, "exclusion": ex, "paper": fooling_rate(kept), "bootstrap": bootstrap_ci(kept, n_boot, seed=seed),
           "by_clothing": rates_by(kept, "clothing"), "by_case": rates_by(kept, "study_case"), "side": side_bias(kept)}
    if mixed:
        out["mixed"] = mixed_model(kept, seed=seed)
    return out


def plot_study(answers, title: str = "", path=None):
    """Three panels: per-rater fooling rates (histogram, the 50 % line), per clothing type
    (Wilson intervals), per trial (sorted)."""
    import matplotlib.pyplot as plt
    df = test_trials(answers)
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.6))
    per = df.groupby("rater_index")["fooled"].mean()
    ax[0].hist(per, bins=np.linspace(0, 1, 21), color="#607d8b")
    ax[0].axvline(0.5, color="k", ls="--", lw=1)
    ax[0].set(xlabel="fooling rate of a rater", ylabel="raters", title="per rater")
    bc = rates_by(df, "clothing")
    ax[1].errorbar(range(len(bc)), bc["rate"], yerr=[bc["rate"] - bc["lo"], bc["hi"] - bc["rate"]], fmt="o", capsize=4)
    ax[1].set_xticks(range(len(bc)), bc["clothing"], rotation=20)
    ax[1].axhline(0.5, color="k", ls="--", lw=1)
    ax[1].set(ylim=(0, 1), ylabel="fooling rate", title="per clothing type (95 % Wilson)")
    bt = rates_by(df, "trial_id").sort_values("rate")
    ax[2].bar(range(len(bt)), bt["rate"], color="#90a4ae")
    ax[2].axhline(0.5, color="k", ls="--", lw=1)
    ax[2].set(ylim=(0, 1), xlabel="pair (sorted)", ylabel="fooling rate", title="per pair")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=100)
    return fig
