"""Study outputs: per-cell metrics, the tidy CSV and the figures."""

from __future__ import annotations

import os

import numpy as np

from .config import METRICS, StudyConfig

__all__ = ["summarize", "write_csv", "plots"]


def summarize(res: dict, success_mm: float) -> dict:
    """One cell's metrics from its per-grasp arrays (NaN-safe: a non-finite error counts as a
    failure and is left out of the percentiles, never silently dropped from the success rate).
    ``infeasible`` counts grasps whose simulated truth was invalid; ``n_<status>`` the grasps the
    solver gave each status other than converged (``n_infeasible``: a contact inside its link).
    Infeasible grasps are left out of the error percentiles (and counted).  Physics logs also
    count the grasps that lost contact or dropped the object, and ``slip_pct`` is 100 x the median
    slip over the median speed of the contacts over the tips (valid grasps)."""
    from ..solution import Status

    pe = np.asarray(res["point_err"], float) * 1e3  # (B, n) mm
    ne = np.rad2deg(np.asarray(res["normal_err"], float))
    st = np.asarray(res["status"])
    feasible = ~np.asarray(res["infeasible"], bool)
    ok = np.isfinite(pe).all(1) & (st == Status.CONVERGED) & (pe.max(1) < success_mm) & feasible
    fin = pe[feasible][np.isfinite(pe[feasible])]
    nfin = ne[feasible][np.isfinite(ne[feasible])]

    def pct(x, q):
        return float(np.percentile(x, q)) if x.size else float("nan")

    out = {}
    if "crb" in res:  # rolling logs: RMS error over every sample, finger and grasp, against the bound
        good = np.isfinite(pe).all(1) & ~np.asarray(res["infeasible"])
        crb = np.asarray(res["crb"], float)[good] * 1e6  # mm^2
        rmse = float(np.sqrt(np.mean(pe[good] ** 2))) if good.any() else float("nan")
        rcrb = float(np.sqrt(np.mean(crb))) if good.any() else float("nan")
        out = dict(rmse_mm=rmse, crb_rms_mm=rcrb, efficiency=rmse / rcrb if rcrb > 0 else float("nan"))
    if "slip" in res:  # physics logs: the flags, and how far the contacts are from rolling
        roll = np.asarray(res["roll_speed"], float)[feasible]
        slip = np.asarray(res["slip"], float)[feasible]
        moving = roll.size and np.median(roll) > 0
        out.update(
            n_lost_contact=int(np.sum(res["lost_contact"])),
            n_dropped=int(np.sum(res["dropped"])),
            slip_pct=float(100 * np.median(slip) / np.median(roll)) if moving else float("nan"),
        )
    return dict(
        point_err_median_mm=pct(fin, 50),
        point_err_p90_mm=pct(fin, 90),
        normal_err_median_deg=pct(nfin, 50),
        normal_err_p90_deg=pct(nfin, 90),
        success_rate=float(ok.mean()),
        converged_rate=float((st == Status.CONVERGED).mean()),
        mean_iterations=float(np.mean(res["iterations"])),
        infeasible=int(np.sum(res["infeasible"])),
        **{f"n_{s.name.lower()}": int(np.sum(st == s)) for s in Status if s != Status.CONVERGED},
        **out,
    )


def model_sensitivity(rows, cfg: StudyConfig) -> list:
    """Per row, the sensitivity to the hand model's error where it is defined: for a cell with
    exactly one model-error factor above 0 (``config.MODEL_FACTORS``), (its median contact error -
    that of the cell without model error and otherwise the same factors) / the factor's level, in
    mm of contact error per mm (tip size, tip offset) or per degree (joint offset); NaN elsewhere."""
    from .config import MODEL_FACTORS

    swept = [f for f in MODEL_FACTORS if f in cfg.factors]
    rest = [f for f in cfg.factors if f not in MODEL_FACTORS]
    floor = {
        tuple(r[f] for f in rest): r["point_err_median_mm"]
        for r in rows
        if all(r.get(f, 0.0) == 0 for f in MODEL_FACTORS)
    }
    out = []
    for r in rows:
        on = [f for f in swept if r[f] > 0]
        base = floor.get(tuple(r[f] for f in rest))
        ok = len(on) == 1 and base is not None and all(r.get(f, 0.0) == 0 for f in MODEL_FACTORS if f not in on)
        out.append((r["point_err_median_mm"] - base) / r[on[0]] if ok else float("nan"))
    return out


def write_csv(rows, path, cfg: StudyConfig):
    """Tidy CSV: one row per cell (atomic rewrite, so an interrupted study leaves a valid file).
    A study that sweeps a model-error factor also gets ``model_sensitivity`` (:func:`model_sensitivity`)."""
    import csv

    from .config import MODEL_FACTORS

    cols = ["cell", *cfg.factors, "grasps", *METRICS, "seconds"]
    if any(f in cfg.factors for f in MODEL_FACTORS):
        cols.insert(cols.index("seconds"), "model_sensitivity")
        rows = [dict(r, model_sensitivity=v) for r, v in zip(rows, model_sensitivity(rows, cfg))]
    tmp = path + ".tmp"
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    os.replace(tmp, path)


def plots(rows, cfg: StudyConfig, out_dir: str) -> list[str]:
    """PNG per swept factor: median (line) and p90 (dashed) contact-point error against the factor
    (rolling logs: the RMS error over every sample (line) and the RMS Cramér-Rao bound (dotted)),
    one line per level of the next swept factor (others pooled by their median); and the success
    rate against every noise factor.  A model-error factor's panel shows it one at a time (the
    other model errors at 0; its lines are the levels of the next factor that is not a model
    error) with the noise-only floor (dash-dotted: the cells without model error) beside each
    line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .config import MODEL_FACTORS

    names = [k for k in cfg.factors if len(cfg.factors[k]) > 1]
    rolling = cfg.source in ("rolling", "physics")
    written = []

    def xs_of(f):
        lv = cfg.factors[f]
        num = all(isinstance(v, (int, float)) for v in lv)
        return lv, num

    for f in names:
        others = [g for g in names if g != f and (f not in MODEL_FACTORS or g not in MODEL_FACTORS)]
        g = others[0] if others else None
        lv, num = xs_of(f)
        fig, axes = plt.subplots(1, 2, figsize=(10, 4))
        for glevel in cfg.factors[g] if g else [None]:
            sel = [r for r in rows if g is None or r[g] == glevel]
            if f in MODEL_FACTORS:  # one model error at a time: the other model errors at 0
                sel = [r for r in sel if all(r.get(h, 0.0) == 0 for h in MODEL_FACTORS if h != f)]
            # rolling logs: the RMS error (line) against the RMS Cramér-Rao bound (dotted)
            lo, hi = ("rmse_mm", "crb_rms_mm") if rolling else ("point_err_median_mm", "point_err_p90_mm")
            med = [np.median([r[lo] for r in sel if r[f] == v]) for v in lv]
            p90 = [np.median([r[hi] for r in sel if r[f] == v]) for v in lv]
            succ = [np.median([r["success_rate"] for r in sel if r[f] == v]) for v in lv]
            x = lv if num else np.arange(len(lv))
            lab = f"{g} = {glevel}" if g else "median"
            (line,) = axes[0].plot(x, med, "o-", label=lab)
            if rolling and g == "estimator":  # the estimators' cells share their logs: one bound
                if glevel == cfg.factors[g][0]:
                    axes[0].plot(x, p90, "k:", label="sqrt(CRB)")
            else:
                axes[0].plot(x, p90, ":" if rolling else "--", color=line.get_color(), alpha=0.6)
            axes[1].plot(x, succ, "o-", color=line.get_color(), label=lab)
            if f in MODEL_FACTORS:
                # the noise-only floor: the cells of this line without any model error
                fl = [r[lo] for r in sel if all(r.get(h, 0.0) == 0 for h in MODEL_FACTORS)]
                if fl:
                    axes[0].axhline(
                        np.median(fl),
                        color=line.get_color(),
                        ls="-.",
                        lw=1,
                        alpha=0.7,
                        label="noise only (no model error)" if g is None else f"{lab}: noise only",
                    )
        for ax in axes:
            if not num:
                ax.set_xticks(np.arange(len(lv)), [str(v) for v in lv])
            elif min(lv) > 0 and max(lv) / min(lv) > 20:
                ax.set_xscale("log")
            ax.set_xlabel(f)
            ax.grid(alpha=0.3)
        if all(r["point_err_median_mm"] > 0 for r in rows):
            axes[0].set_yscale("log")
        axes[0].set_ylabel(
            "contact-point RMS error [mm] (line), sqrt(CRB) (dotted)"
            if rolling
            else "contact-point error [mm] (median: line, p90: dashed)"
        )
        axes[1].set_ylabel(f"success rate (converged, error < {cfg.success_mm:g} mm)")
        axes[1].set_ylim(-0.02, 1.02)
        axes[0].legend(fontsize=8)
        fig.suptitle(f"{cfg.name}: {cfg.grasps} grasps per cell, source {cfg.source}")
        fig.tight_layout()
        p = os.path.join(out_dir, f"error_vs_{f}.png")
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)
    return written
