"""Evaluation report of a fit: PNG figures and one JSON document.

``write_report(result, data, out_dir, dataset=None)`` writes

- ``report.json``: held-out and training relative L2 errors (mean, median, max; against the
  observation over observed texels, and against the noiseless truth over all valid texels when
  the data are simulated), per-impulse errors, recovered-map statistics and, for simulated data,
  the Pearson correlation of log sigma_a / log sigma_s' with the truth maps per channel, eta;
- ``loss.png``: training loss and held-out error against the step;
- ``holdout_hits.png``: for a few held-out hits, observed / predicted / truth textures (log10)
  and the radial profile (value against 3D distance from the hit);
- ``maps.png``: recovered maps beside the truth maps, and a scatter of one against the other;
- ``per_impulse.png``: per-impulse errors, training and held-out.

The fit returns its result and writes no report; the caller (``torchsss fit``, the benchmark)
calls ``write_report``. Imports ``torchsss.fit.evaluate`` and ``torchsss.io`` only: never the
fit loop, the checkpoints or the CLI (the result and the data are duck-typed).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from torchsss.fit.evaluate import evaluate, predict
from torchsss.io.files import atomic_write, write_json

__all__ = ["write_report", "truth_maps", "map_correlations"]


def truth_maps(dataset) -> dict | None:
    """``{"sigma_a": (C, N), "sigma_s_prime": (C, N), "eta": float}`` of a simulated dataset at
    the valid texels (channels ``sigma_a.<wl>nm`` of ``truth/material.exr``), else ``None``."""
    if dataset is None:
        return None
    entry = (dataset.manifest.get("truth") or {}).get("material")
    if not entry:
        return None
    path = Path(dataset.root) / entry
    if not path.is_file():
        return None
    from torchsss.io.exr import read_exr

    img = read_exr(path)
    chans = list(img.channels)
    vi = torch.as_tensor(np.asarray(dataset.atlas.valid_index))
    out = {}
    for name in ("sigma_a", "sigma_s_prime"):
        rows = []
        for w in dataset.wavelengths_nm:
            key = f"{name}.{w:g}nm"
            if key not in chans:
                return None
            rows.append(torch.as_tensor(img.data[chans.index(key)]).reshape(-1)[vi])
        out[name] = torch.stack(rows).double()
    eta = dataset.manifest.get("eta")
    out["eta"] = None if eta is None else float(eta)
    return out


def _pearson(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.double() - a.double().mean(), b.double() - b.double().mean()
    den = float(a.norm() * b.norm())
    return float((a * b).sum()) / den if den > 0 else float("nan")


def map_correlations(model, truth: dict, texels=None) -> dict:
    """Per-channel Pearson correlation of the log maps with the truth (over ``texels``, default
    all valid) and the median relative error of each map."""
    p = model.prior
    rec = {"sigma_a": p.sigma_a().detach().cpu().double(),
           "sigma_s_prime": p.sigma_s_prime().detach().cpu().double()}
    out = {}
    for name in ("sigma_a", "sigma_s_prime"):
        r, t = rec[name], truth[name]
        if texels is not None:
            r, t = r[:, texels], t[:, texels]
        out[name] = {
            "pearson_log": [_pearson(r[c].log(), t[c].log()) for c in range(r.shape[0])],
            "median_rel_error": [float(((r[c] - t[c]).abs() / t[c]).median())
                                 for c in range(r.shape[0])],
            "truth_log_std": [float(t[c].log().std()) for c in range(r.shape[0])],
        }
    return out


def _stats(xs) -> dict:
    if not xs:
        return {"mean": None, "median": None, "max": None, "n": 0}
    a = np.asarray(xs, np.float64)
    return {"mean": float(a.mean()), "median": float(np.median(a)), "max": float(a.max()),
            "n": int(a.size)}


def _tick_label(v: float, _pos=None) -> str:
    """A short tick label: ``0.05``, ``1.25``, else ``3x10^-5`` in mathtext."""
    if v == 0 or 1e-3 <= abs(v) < 1e4:
        return f"{v:.3g}"
    m, e = f"{v:.0e}".split("e")
    return rf"${m}\times10^{{{int(e)}}}$" if m != "1" else rf"$10^{{{int(e)}}}$"


def _log_ticks(ax, axis: str = "y") -> None:
    """Tick a log ``axis`` of ``ax`` so that its labels cannot collide (matplotlib labels every
    minor tick of a short view, ``4x10^-2 5x10^-2 ...``, which overlap on a small axes): under a
    decade of view three plain ticks, under 2.5 decades ticks at 1 and 3 per decade, else at
    most six labelled powers of ten; minor ticks unlabelled. Call after plotting (the view
    decides)."""
    from matplotlib import ticker

    a = ax.yaxis if axis == "y" else ax.xaxis
    lo, hi = sorted(ax.get_ylim() if axis == "y" else ax.get_xlim())
    decades = np.log10(hi / lo) if lo > 0 else np.inf
    if decades < 1:
        a.set_major_locator(ticker.MaxNLocator(nbins=3))
        a.set_minor_locator(ticker.NullLocator())
        a.set_major_formatter(ticker.FuncFormatter(_tick_label))
    elif decades < 2.5:
        a.set_major_locator(ticker.LogLocator(subs=(1.0, 3.0)))
        a.set_major_formatter(ticker.FuncFormatter(_tick_label))
    else:
        a.set_major_locator(ticker.LogLocator(numticks=6))
        a.set_major_formatter(ticker.LogFormatterSciNotation())
    a.set_minor_formatter(ticker.NullFormatter())


def _colorbar(fig, im, ax, label: str, integer: bool = False):
    """A colour bar beside ``ax`` (one axes or a list) with at most five ticks (whole numbers
    when ``integer``); large or small values get a ``x10^n`` offset above the bar rather than
    long labels."""
    from matplotlib import ticker

    cb = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.03, label=label)
    cb.locator = ticker.MaxNLocator(nbins=4, integer=integer)
    fmt = ticker.ScalarFormatter(useMathText=True)
    fmt.set_powerlimits((-2, 3))
    cb.formatter = fmt
    cb.update_ticks()
    return cb


def _save_fig(fig, path: Path) -> None:
    with atomic_write(path, "wb", suffix=".png") as f:
        fig.savefig(f, format="png", dpi=110, bbox_inches="tight")


def write_report(result, data, out_dir, dataset=None, max_hits: int = 3) -> dict:
    """Write the report of ``result`` (``torchsss.fit.FitResult``) on ``data`` (``ImpulseData``,
    ``result.data`` when ``fit`` made it) to ``out_dir``; returns the JSON document."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    model = result.model
    hist = result.history
    ev_tr = evaluate(model, data, result.train)
    ev_ho = result.holdout_eval
    truth = truth_maps(dataset)
    doc = {
        "steps": result.steps,
        "fit_seconds": result.seconds,
        "final_loss": hist["loss"][-1] if hist["loss"] else None,
        "train": {"rel_l2_observed": _stats(ev_tr["rel_l2_observed"]),
                  "rel_l2_truth": _stats(ev_tr["rel_l2_truth"] or [])},
        "holdout": {"rel_l2_observed": _stats(ev_ho["rel_l2_observed"]),
                    "rel_l2_truth": _stats(ev_ho["rel_l2_truth"] or [])},
        "eta": float(model.prior.eta().detach()),
        "split_radius_mm": model.split_radius_mm,
        "per_impulse": [],
    }
    for split, ev in (("train", ev_tr), ("holdout", ev_ho)):
        for k, iid in enumerate(ev["ids"]):
            doc["per_impulse"].append({
                "id": iid, "split": split, "channel": ev["channel"][k],
                "rel_l2_observed": ev["rel_l2_observed"][k],
                "rel_l2_truth": None if ev["rel_l2_truth"] is None else ev["rel_l2_truth"][k],
            })
    # (N,) observed in any impulse; a streamed ImpulseData gets it from its pack, or reads the
    # masks once
    observed_any = data.observed_any() if hasattr(data, "observed_any") else data.mask.any(0)
    if truth is not None:
        doc["maps"] = {"all_valid_texels": map_correlations(model, truth),
                       "observed_texels": map_correlations(model, truth, observed_any.cpu())}
        doc["eta_truth"] = truth["eta"]

    # loss curve
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.5), layout="constrained")
    if hist["loss"]:
        ax[0].semilogy(hist["step"], hist["loss"], lw=0.8, label="loss")
        ax[0].semilogy(hist["step"], hist["data_loss"], lw=0.8, label="data term")
    ax[0].set_xlabel("step")
    ax[0].set_title("training loss")
    ax[0].legend()
    if hist["eval_step"]:
        ax[1].semilogy(hist["eval_step"], hist["holdout_rel_l2"], "o-", label="vs observed")
        if any(v is not None for v in hist["holdout_truth_rel_l2"]):
            ax[1].semilogy(hist["eval_step"], hist["holdout_truth_rel_l2"], "s-",
                           label="vs truth")
        ax[1].legend()
    ax[1].set_xlabel("step")
    ax[1].set_title("held-out relative L2")
    for a in ax:
        if a.get_yscale() == "log":
            _log_ticks(a)
    _save_fig(fig, out / "loss.png")
    plt.close(fig)

    # held-out hits
    hits = list(result.holdout)[:max_hits]
    if hits:
        pred = predict(model, data, hits)
        H, W = model.texture_size
        vi = model.valid_index.cpu()
        pos = model.local.position.detach().cpu()
        ncol = 4 if data.truth is not None else 3
        fig, axes = plt.subplots(len(hits), ncol, figsize=(3.3 * ncol, 3.0 * len(hits)),
                                 squeeze=False, layout="constrained")
        for r, i in enumerate(hits):
            obs = data.response[i].clone()
            obs[~data.mask[i]] = float("nan")
            panels = [("observed", obs), ("predicted", pred[r])]
            if data.truth is not None:
                panels.append(("truth", data.truth[i]))
            ref = data.truth[i] if data.truth is not None else data.response[i]
            vmax = float(np.log10(max(float(ref.max()), 1e-30)))
            for c, (title, v) in enumerate(panels):
                img = np.full(H * W, np.nan)
                vals = v.double().numpy()
                img[vi.numpy()] = np.log10(np.where(vals > 0, vals, np.nan))
                im = axes[r, c].imshow(img.reshape(H, W), vmin=vmax - 6, vmax=vmax,
                                       cmap="magma", interpolation="nearest")
                axes[r, c].set_title(f"{data.ids[i]} {title}")
                axes[r, c].axis("off")
            # one bar for the row's texture panels, which share vmin / vmax
            _colorbar(fig, im, list(axes[r, :len(panels)]), "log10 mm^-2", integer=True)
            d = (pos - pos[data.texel[i]]).norm(dim=1).numpy()
            a = axes[r, ncol - 1]
            m = data.mask[i].numpy()
            a.semilogy(d[m], np.clip(data.response[i].numpy()[m], 1e-30, None), ".", ms=1.5,
                       alpha=0.4, label="observed")
            if data.truth is not None:
                a.semilogy(d, np.clip(data.truth[i].numpy(), 1e-30, None), ".", ms=1.5,
                           alpha=0.6, label="truth")
            a.semilogy(d, np.clip(pred[r].numpy(), 1e-30, None), ".", ms=1.5, alpha=0.6,
                       label="predicted")
            a.set_ylim(10 ** (vmax - 7), 10 ** (vmax + 0.5))
            a.set_xlabel("distance from hit [mm]")
            a.set_title("radial profile")
            a.legend(markerscale=5, fontsize=7)
            _log_ticks(a)
        _save_fig(fig, out / "holdout_hits.png")
        plt.close(fig)

    # maps
    rec = {"sigma_a": model.prior.sigma_a().detach().cpu(),
           "sigma_s_prime": model.prior.sigma_s_prime().detach().cpu()}
    H, W = model.texture_size
    vi = model.valid_index.cpu().numpy()
    C = model.channels
    ncol = 3 if truth is not None else 1
    fig, axes = plt.subplots(2 * C, ncol, figsize=(3.4 * ncol, 2.8 * 2 * C), squeeze=False,
                             layout="constrained")
    for k, name in enumerate(("sigma_a", "sigma_s_prime")):
        for c in range(C):
            row = k * C + c
            pairs = [("recovered", rec[name][c])]
            if truth is not None:
                pairs.append(("truth", truth[name][c].float()))
            lo = min(float(v.min()) for _, v in pairs)
            hi = max(float(v.max()) for _, v in pairs)
            for col, (title, v) in enumerate(pairs):
                img = np.full(H * W, np.nan)
                img[vi] = v.numpy()
                im = axes[row, col].imshow(img.reshape(H, W), vmin=lo, vmax=hi, cmap="viridis",
                                           interpolation="nearest")
                axes[row, col].set_title(f"{name} ch{c} {title}", fontsize=8)
                axes[row, col].axis("off")
            _colorbar(fig, im, list(axes[row, :len(pairs)]), "mm^-1")
            if truth is not None:
                a = axes[row, 2]
                a.loglog(truth[name][c].numpy(), rec[name][c].numpy(), ".", ms=1, alpha=0.3)
                a.plot([lo, hi], [lo, hi], "k-", lw=0.5)
                r_ = doc["maps"]["all_valid_texels"][name]["pearson_log"][c]
                a.set_title(f"recovered vs truth, r(log) = {r_:.3f}", fontsize=8)
                _log_ticks(a, "x")
                _log_ticks(a, "y")
    _save_fig(fig, out / "maps.png")
    plt.close(fig)

    # per-impulse errors
    fig, ax = plt.subplots(figsize=(8, 3.2), layout="constrained")
    key = "rel_l2_truth" if data.truth is not None else "rel_l2_observed"
    for split, marker in (("train", "."), ("holdout", "o")):
        rows = [e for e in doc["per_impulse"] if e["split"] == split]
        ax.semilogy(range(len(rows)), [e[key] for e in rows], marker, ls="none", label=split)
    ax.set_xlabel("impulse (by split)")
    ax.set_ylabel(key.replace("_", " "))
    ax.legend()
    _log_ticks(ax)
    _save_fig(fig, out / "per_impulse.png")
    plt.close(fig)

    write_json(out / "report.json", doc)
    return doc
