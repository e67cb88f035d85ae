"""The paper's section-5 simulation, reproduced end to end (``contactjax demo``,
``scripts/reproduce_paper.py``).

Scenario (paper, sec. 5): the DLR-Hand-II-like hand (``assets/scenes/dlr3_sphere.xml``: three
fingers, 12 mm spherical tips, a 30 mm sphere), the object moved for 30 s in four 7.5 s segments
of one sine period (1/7.5 Hz) each, of different amplitude and direction, logged at 25 ms; the
latitudinal estimate of finger 2 started at 33 deg.  Ground truth from the exact rolling
simulator (:mod:`contactjax.sim.kinematic`); joint logs -> MJX fingertip kinematics -> observer
(:mod:`contactjax.observer`).  Nothing about the object (size, curvature) is given to the observer.

Outputs: fig. 7 (error landscape L(u) of finger 2 for the object velocities of the four
segments), fig. 8 (true vs estimated latitude), fig. 9 (estimation error of both parameters),
a table of the paper's figures beside ours, and the error under encoder-like joint noise.
"""

from __future__ import annotations

import os
import time

import numpy as np

__all__ = ["PAPER", "NOISE_LEVELS", "run", "figures", "table", "batched_observer"]

#: the paper's reported figures (sec. 5)
PAPER = {"lat_err_deg": "5-7", "lon_err_deg": "about 20", "area_mm2": "about 2", "cycle_ms": "about 5"}

#: joint noise levels (std of qpos in rad, std of qvel in rad/s); the motion's joint speeds are
#: about 0.05 rad/s.  "fine": a 14-bit encoder with filtered velocity; "typical": 0.01 deg
#: resolution, velocity by differencing at 25 ms; "coarse": ten times that.
NOISE_LEVELS = (("none", 0.0, 0.0), ("fine", 2e-5, 2e-4), ("typical", 5e-5, 2e-3), ("coarse", 5e-4, 1e-2))

_ROOT = os.path.join(os.path.dirname(__file__), "..", "assets")


def _wrap_deg(x):
    return np.degrees(np.angle(np.exp(1j * x)))


def run(
    seconds: float = 30.0,
    start_lat_deg: float = 33.0,
    noise_seeds: int = 8,
    rich: bool = False,
    progress=None,
    smoother: bool = True,
) -> dict:
    """Simulate, observe and measure.  Returns a dict of numpy arrays and timings.

    progress: optional callable(label) called as each stage starts.  smoother: also refine the
    observer's trajectory of the paper motion over the whole log (:func:`contactjax.smoother.smooth`
    started at it, joint-velocity noise model of each level) on the noise-free log and the first
    noisy log of each level.
    """
    import jax
    import jax.numpy as jnp

    from .hands import Hand
    from .sim.kinematic import RollingScene, paper_motion, rich_motion, simulate

    say = progress or (lambda label: None)
    hand = Hand.from_mjcf(os.path.join(_ROOT, "scenes", "dlr3_sphere.xml"), "f1_tip,f2_tip,f3_tip")
    scene = RollingScene.from_hand(hand)
    tips = hand.surfaces
    out = {"tips": hand.tip_names, "timings": {}}
    motions = {"paper": paper_motion(seed=0)}
    if rich:
        motions["rich"] = rich_motion(seconds, seed=0)
    # one compiled program: every log (noise-free and noisy) runs through the vmapped observer
    v_track = batched_observer(tips)
    rng = np.random.default_rng(0)
    for name, mo in motions.items():
        say(f"simulating the {name} motion ({seconds:g} s, exact rolling)")
        t0 = time.time()
        sim = jax.jit(lambda q, mo=mo: simulate(scene, q, mo, seconds))(hand.model.key_qpos[0])
        sim = jax.tree_util.tree_map(np.asarray, sim)
        out["timings"][f"simulate_{name}"] = time.time() - t0
        u0 = sim["true_u"][0].copy()
        u0[1, 1] = np.radians(start_lat_deg)
        # the noise-free log first, then noise_seeds logs per noise level (paper motion only)
        levels = NOISE_LEVELS if name == "paper" else NOISE_LEVELS[:1]
        qs, vs = [sim["qpos"]], [sim["qvel"]]
        for _, sq, sv in levels[1:]:
            for _ in range(noise_seeds):
                qs.append(sim["qpos"] + sq * rng.normal(size=sim["qpos"].shape))
                vs.append(sim["qvel"] + sv * rng.normal(size=sim["qvel"].shape))
        qs, vs = np.stack(qs), np.stack(vs)
        B, T = qs.shape[:2]
        say(f"fingertip kinematics through MJX ({name} motion, {B} logs)")
        P, V = hand.log_kinematics(jnp.asarray(qs.reshape(B * T, -1)), jnp.asarray(vs.reshape(B * T, -1)))
        P = P.reshape((B, T) + P.shape[1:])
        V = V.reshape((B, T) + V.shape[1:])
        say(f"observer on the {name} motion: {B} logs, batched ({B * T} grasp-cycles)")
        u0b = jnp.broadcast_to(jnp.asarray(u0), (B,) + u0.shape)
        t0 = time.time()
        e = v_track(P, V, u0b)
        jax.block_until_ready(e.u)
        out["timings"][f"observer_first_{name}"] = time.time() - t0
        if name == "paper":
            t0 = time.time()
            jax.block_until_ready(v_track(P, V, u0b).u)
            out["timings"]["batched_cycles_per_s"] = B * T / (time.time() - t0)
        e = jax.tree_util.tree_map(np.asarray, e)
        err = _wrap_deg(e.u - sim["true_u"][None])
        perr = np.linalg.norm(e.point - sim["true_point"][None], axis=-1)
        est = jax.tree_util.tree_map(lambda a: a[0], e)
        out[name] = dict(sim=sim, est=est, u0=u0, err=err[0], point_err=perr[0])
        if name == "paper" and smoother:
            out["smooth"] = _smooth_logs(hand, levels, noise_seeds, qs, P, V, e, sim, say, out["timings"])
        if name == "paper":
            out["poses"], out["twists"] = np.asarray(P[0]), np.asarray(V[0])
            S = noise_seeds
            out["noise"] = dict(
                err=np.concatenate([np.repeat(err[:1], S, 0), err[1:]]).reshape(len(levels), S, T, -1, 2),
                point_err=np.concatenate([np.repeat(perr[:1], S, 0), perr[1:]]).reshape(len(levels), S, T, -1),
            )

    # --- fig. 7: L(u) of finger 2 over its two parameters, one sample per segment -----------------
    say("error landscapes L(u) (fig. 7)")
    out["landscape"] = _landscapes(tips, out["poses"], out["twists"], sim)
    return out


_BATCHED = {}


def _smooth_logs(hand, levels, S, qs, P, V, e, sim, say, timings):
    """The whole-log smoother started at the observer's trajectory (a forward pass then the
    smoother), on log 0 (noise-free) and the first noisy log of each level: point errors (L, T, n)
    in metres."""
    import jax.numpy as jnp

    from . import smoother as S_

    say("smoother on the paper motion: the observer's trajectory refined over the whole log, one log per level")
    t0 = time.time()
    times = jnp.asarray(sim["time"])
    perr = []
    for li, (_, _, sv) in enumerate(levels):
        b = 0 if li == 0 else 1 + (li - 1) * S
        # the noise model of the level; the noise-free log gets the finest level's (a weight, not a claim)
        cov = S_.twist_covariance(hand, jnp.asarray(qs[b]), max(sv, levels[1][2] if len(levels) > 1 else 1e-4))
        sm = S_.smooth(
            hand.surfaces,
            P[b],
            V[b],
            times,
            init=jnp.asarray(e.u[b]),
            kappa0=jnp.asarray(e.curvature[b]),
            twist_cov=cov,
        )
        perr.append(np.linalg.norm(np.asarray(sm.point) - sim["true_point"], axis=-1))
    timings["smoother_paper"] = time.time() - t0
    return dict(point_err=np.stack(perr))


def batched_observer(tips, weights=None):
    """``jit(vmap(track))`` for these tips (one compiled program per tips/weights, reused):
    (poses (B, T, n, 4, 4), twists (B, T, n, 6), u0 (B, n, 2)) -> Estimate with axes (B, T)."""
    import jax

    from .observer import ObserverWeights, track

    weights = ObserverWeights() if weights is None else weights
    leaves = [(type(t).__name__, tuple(np.asarray(x).tobytes() for x in jax.tree_util.tree_leaves(t))) for t in tips]
    key = (tuple(leaves), tuple(float(x) for x in weights))  # by value: surfaces hold arrays
    if key not in _BATCHED:
        _BATCHED[key] = jax.jit(jax.vmap(lambda p, v, u0: track(tips, p, v, init=u0, weights=weights)))
    return _BATCHED[key]


def _landscapes(tips, poses, twists, sim, finger=1, n_lon=121, n_lat=81):
    """L over finger's (u1, u2) with the other contacts at the truth, at the peak velocity of each
    of the four 7.5 s segments (a single sample: L vanishes along a curve through the truth)."""
    import jax
    import jax.numpy as jnp

    from .contact import get_model
    from .residual import objective, prepare

    model = get_model("rolling-twist")
    tu = sim["true_u"]
    ks = [int(round((s * 7.5 + 1.875) / 0.025)) for s in range(4)]
    lat = np.radians(np.linspace(-60, 85, n_lat))
    grids, lons, truth = [], [], []

    @jax.jit
    def grid(U, P, V, pts):
        meas = prepare(P, V)
        anc = [t.anchor_from_point(s) for t, s in zip(tips, pts)]

        def L(u):
            a = list(anc)
            a[finger] = tips[finger].point(u)
            return objective(model, "closed", tips, tuple(a), jnp.zeros((len(tips), 2)), meas)

        return jax.vmap(jax.vmap(L))(U)

    for k in ks:
        lon0 = tu[k, finger, 0]
        lon = lon0 + np.radians(np.linspace(-90, 90, n_lon))  # centred on this sample's truth
        lons.append(lon)
        truth.append(tu[k, finger])
        U = jnp.stack(jnp.meshgrid(jnp.asarray(lon), jnp.asarray(lat), indexing="xy"), -1)
        grids.append(
            np.asarray(
                grid(
                    U,
                    jnp.asarray(poses[k : k + 1]),
                    jnp.asarray(twists[k : k + 1]),
                    jnp.asarray(sim["true_point_local"][k]),
                )
            )
        )
    return dict(
        lon=np.stack(lons),
        lat=lat,
        L=np.stack(grids),
        samples=np.asarray(ks),
        truth=np.stack(truth),
        twist=sim["object_twist"][ks],
    )


def _final(err, t, last=5.0):
    """(value at the end, mean |.| over the last ``last`` seconds) per finger and parameter."""
    sel = t >= t[-1] - last + 1e-9
    return err[-1], np.mean(np.abs(err[sel]), axis=0)


def table(res) -> str:
    """The paper's figures beside ours (text)."""
    t = res["paper"]["sim"]["time"]
    rows = []
    r = 12.0  # mm, tip radius
    for name in [k for k in ("paper", "rich") if k in res]:
        err = res[name]["err"]
        end, last = _final(err, t)
        lat = np.max(np.abs(end[:, 1]))
        lon = np.max(np.abs(end[:, 0]))
        lat_m = np.max(last[:, 1])
        lon_m = np.max(last[:, 0])
        # area of the error patch (lat x lon cos(lat)) on the tip, mm^2, worst finger
        tl = res[name]["sim"]["true_u"][-1, :, 1]
        area = np.max(np.radians(np.abs(end[:, 1])) * np.radians(np.abs(end[:, 0])) * np.cos(tl)) * r * r
        pe = np.max(res[name]["point_err"][-1]) * 1e3
        rows.append((name, lat, lon, lat_m, lon_m, area, pe))
    lines = [
        "                              paper (sec. 5)     contactjax",
        f"{'':<30}{'':<19}" + "".join(f"{n + ' motion':>16}" for n, *_ in rows),
    ]
    lines.append(
        f"{'latitude error at 30 s':<30}{PAPER['lat_err_deg'] + ' deg':<19}"
        + "".join(f"{x[1]:>12.3f} deg" for x in rows)
    )
    lines.append(
        f"{'longitude error at 30 s':<30}{PAPER['lon_err_deg'] + ' deg':<19}"
        + "".join(f"{x[2]:>12.3f} deg" for x in rows)
    )
    lines.append(f"{'  mean |lat err|, last 5 s':<30}{'':<19}" + "".join(f"{x[3]:>12.3f} deg" for x in rows))
    lines.append(f"{'  mean |lon err|, last 5 s':<30}{'':<19}" + "".join(f"{x[4]:>12.3f} deg" for x in rows))
    lines.append(
        f"{'error area on the tip':<30}{PAPER['area_mm2'] + ' mm^2':<19}" + "".join(f"{x[5]:>11.2e} mm2" for x in rows)
    )
    lines.append(f"{'contact point error at 30 s':<30}{'':<19}" + "".join(f"{x[6]:>13.3f} mm" for x in rows))
    if "smooth" in res:
        pe = res["smooth"]["point_err"][0]  # (T, n), the noise-free log
        lines.append(
            f"{'  smoother, whole log':<30}{'':<19}{pe[-1].max() * 1e3:>13.3g} mm"
            f"   (the observer's trajectory refined; median over the log {np.median(pe.max(-1)) * 1e3:.2g} mm)"
        )
    tm = res["timings"]
    lines.append(
        f"{'observer cost per grasp-cycle':<30}{PAPER['cycle_ms'] + ' ms':<19}"
        f"{1e6 / tm['batched_cycles_per_s']:>13.1f} us"
        f"   (batched: {tm['batched_cycles_per_s']:.3g} grasp-cycles/s; one-grasp latency: benchmarks/RESULTS.md)"
    )
    lines.append("(worst of the three fingers; finger 2's latitude started at 33 deg, the truth is 16.7 deg)")
    lines.append("")
    lines.append("joint noise (std qpos rad / qvel rad/s), paper motion, median over seeds of the worst finger:")
    lines.append(
        f"{'level':<10}{'qpos':>9}{'qvel':>9}{'lat @30s':>12}{'lon @30s':>12}"
        f"{'mean lat 5s':>13}{'mean lon 5s':>13}{'point @30s':>13}"
        + (f"{'smoother @30s':>15}{'smoother med':>14}" if "smooth" in res else "")
    )
    nz = res["noise"]
    for li, (lab, sq, sv) in enumerate(NOISE_LEVELS):
        err = nz["err"][li]  # (S, T, n, 2)
        end = np.abs(err[:, -1])  # (S, n, 2)
        sel = t >= t[-1] - 5.0 + 1e-9
        mean5 = np.mean(np.abs(err[:, sel]), axis=1)  # (S, n, 2)
        pe = nz["point_err"][li][:, -1].max(-1) * 1e3
        lines.append(
            f"{lab:<10}{sq:>9.0e}{sv:>9.0e}{np.median(end[..., 1].max(-1)):>8.2f} "
            f"deg{np.median(end[..., 0].max(-1)):>8.2f} deg"
            f"{np.median(mean5[..., 1].max(-1)):>9.2f} deg{np.median(mean5[..., 0].max(-1)):>9.2f} "
            f"deg{np.median(pe):>10.3f} mm"
            + (
                f"{res['smooth']['point_err'][li][-1].max() * 1e3:>12.3f} mm"
                f"{np.median(res['smooth']['point_err'][li].max(-1)) * 1e3:>11.3f} mm"
                if "smooth" in res
                else ""
            )
        )
    if "smooth" in res:
        lines.append(
            "(smoother: contactjax.smoother.smooth started at the observer's trajectory, one log per level "
            "(the first seed), worst finger; median over all samples)"
        )
    return "\n".join(lines)


def figures(res, outdir) -> list[str]:
    """Write fig7_landscape.png, fig8_latitude.png, fig9_error.png (and fig9_rich_error.png if
    the rich motion ran) into outdir; returns the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(outdir, exist_ok=True)
    paths = []
    t = res["paper"]["sim"]["time"]
    names = res["tips"]
    seg = (7.5, 15.0, 22.5)

    # fig. 7
    ls = res["landscape"]
    fig, axs = plt.subplots(1, 4, figsize=(15, 3.9), sharey=True)
    for j, ax in enumerate(axs):
        Lg = ls["L"][j]
        im = ax.pcolormesh(
            np.degrees(ls["lon"][j]),
            np.degrees(ls["lat"]),
            np.log10(Lg + 1e-30 + Lg.max() * 1e-12),
            shading="auto",
            cmap="viridis",
        )
        ax.plot(np.degrees(ls["truth"][j, 0]), np.degrees(ls["truth"][j, 1]), "r+", ms=12, mew=2, label="true contact")
        v, w = ls["twist"][j, :3], ls["twist"][j, 3:]
        ax.set_title(
            f"segment {j + 1}: |v_o|={np.linalg.norm(v) * 1e3:.1f} mm/s, |w_o|={np.linalg.norm(w):.3f} rad/s",
            fontsize=8,
        )
        ax.set_xlabel("longitude u1 [deg]")
        fig.colorbar(im, ax=ax, shrink=0.85, label="log10 L")
    axs[0].set_ylabel("latitude u2 [deg]")
    axs[0].legend(loc="lower left", fontsize=8)
    fig.suptitle(
        "fig. 7: error landscape L(u) of finger 2 (one sample at each segment's peak velocity, other contacts at the "
        "truth)",
        fontsize=10,
    )
    fig.tight_layout()
    p = os.path.join(outdir, "fig7_landscape.png")
    fig.savefig(p, dpi=90)
    plt.close(fig)
    paths.append(p)

    # fig. 8
    sim, est = res["paper"]["sim"], res["paper"]["est"]
    fig, ax = plt.subplots(figsize=(9, 4.2))
    cols = ["C0", "C1", "C2"]
    for i, nm in enumerate(names):
        ax.plot(t, np.degrees(sim["true_u"][:, i, 1]), color=cols[i], lw=2.2, alpha=0.45, label=f"{nm} true")
        ax.plot(t, np.degrees(est.u[:, i, 1]), color=cols[i], lw=1.0, ls="--", label=f"{nm} estimated")
    for s in seg:
        ax.axvline(s, color="0.75", lw=0.8)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("latitude u2 [deg]")
    ax.set_title(
        "fig. 8: true (thick) and estimated (dashed) latitudinal contact parameter; finger 2 started at 33 deg",
        fontsize=9,
    )
    ax.legend(fontsize=7, ncol=3, loc="upper right")
    fig.tight_layout()
    p = os.path.join(outdir, "fig8_latitude.png")
    fig.savefig(p, dpi=100)
    plt.close(fig)
    paths.append(p)

    # fig. 9 (and the rich motion)
    for name in [k for k in ("paper", "rich") if k in res]:
        err = res[name]["err"]
        fig, axs = plt.subplots(3, 1, figsize=(9, 7.5), sharex=True)
        for i, nm in enumerate(names):
            axs[0].plot(t, err[:, i, 1], color=cols[i], lw=1, label=nm)
            axs[1].plot(t, err[:, i, 0], color=cols[i], lw=1, label=nm)
            axs[2].semilogy(t, res[name]["point_err"][:, i] * 1e3 + 1e-6, color=cols[i], lw=1, label=nm)
        for a in axs[:2]:
            a.axhline(0, color="k", lw=0.5)
            a.set_ylim(-8, 8)
        axs[0].set_ylabel("latitude error [deg]")
        axs[1].set_ylabel("longitude error [deg]")
        axs[2].set_ylabel("contact point error [mm]")
        axs[2].set_xlabel("time [s]")
        if name == "paper":
            nz = res["noise"]
            for lab, ls_ in (("fine", "--"), ("typical", ":")):
                li = [x[0] for x in NOISE_LEVELS].index(lab)
                axs[2].semilogy(
                    t,
                    np.median(nz["point_err"][li].max(-1), axis=0) * 1e3,
                    color="k",
                    lw=0.8,
                    ls=ls_,
                    label=f"{lab} joint noise (median of seeds, worst finger)",
                )
            if "smooth" in res:
                sm = res["smooth"]["point_err"]
                axs[2].semilogy(
                    t, sm[0].max(-1) * 1e3 + 1e-6, color="m", lw=1.2, label="smoother, noise-free (worst finger)"
                )
                li = [x[0] for x in NOISE_LEVELS].index("fine")
                axs[2].semilogy(t, sm[li].max(-1) * 1e3, color="m", lw=0.8, ls="--", label="smoother, fine joint noise")
            for a in axs:
                for s in seg:
                    a.axvline(s, color="0.75", lw=0.8)
        axs[0].set_title(
            f"fig. 9: estimation error, {name} motion (error axes clipped at +-8 deg; finger 2 starts 16 deg off)",
            fontsize=9,
        )
        axs[0].legend(fontsize=8)
        axs[2].legend(fontsize=7)
        fig.tight_layout()
        p = os.path.join(outdir, "fig9_error.png" if name == "paper" else f"fig9_{name}_error.png")
        fig.savefig(p, dpi=100)
        plt.close(fig)
        paths.append(p)
    return paths
