"""The fit report's figures: no label, tick, title or colour-bar text collides with another text
or runs into another axes (issue 14: the colour-bar labels overlapped the radial profiles' and
the scatter plots' ticks, and the log axes' minor tick labels overlapped one another)."""

from __future__ import annotations

import itertools

import pytest
from test_fit import plane_atlas, small_config, synthetic_data, truth_model

from torchsss import fit as F
from torchsss.fit import report


def drawn_texts(fig) -> list:
    """``(text, bbox)`` of every non-empty text that a draw of ``fig`` puts on the canvas (tick
    labels outside the view, hidden ones and empty ones are not drawn, so are not listed)."""
    from matplotlib.text import Text

    seen = []
    draw = Text.draw

    def record(self, renderer):
        draw(self, renderer)
        if self.get_visible() and self.get_text().strip():
            seen.append((self, self.get_window_extent(renderer)))

    Text.draw = record
    try:
        fig.canvas.draw()
    finally:
        Text.draw = draw
    return seen


def collisions(fig, slack_px: float = 1.0) -> list[str]:
    """Text pairs whose boxes overlap, and texts that run into an axes other than their own
    (a colour bar's ticks into the next plot); boxes shrunk by ``slack_px`` first."""
    texts = drawn_texts(fig)
    boxes = [(t, b.padded(-slack_px)) for t, b in texts]
    out = [f"{a.get_text()!r} overlaps {b.get_text()!r}"
           for (a, ba), (b, bb) in itertools.combinations(boxes, 2) if ba.overlaps(bb)]
    r = fig.canvas.get_renderer()
    for ax in [*fig.axes, *(c for a in fig.axes for c in a.child_axes)]:  # insets too
        if not ax.get_visible():
            continue
        box = ax.get_window_extent(r).padded(-slack_px)
        for t, b in boxes:
            owner = t.axes
            if owner is not ax and b.overlaps(box):
                out.append(f"{t.get_text()!r} runs into axes {ax.get_title() or ax.get_label()!r}")
    return out


@pytest.fixture(scope="module")
def figures(tmp_path_factory):
    """The report's figures (by file name) of a tiny fit with truth maps: all four layouts
    (the maps figure with its truth and scatter columns, the held-out hits with their truth)."""
    cfg = small_config(optim={"steps": 6})
    truth, _ = truth_model(cfg)
    data = synthetic_data(truth, list(range(0, truth.n_texels, 19)), noise=1.0)
    model, _ = F.build_model(plane_atlas(), cfg, 1)
    res = F.fit(model, data, cfg, progress=False)
    p = truth.prior
    maps = {"sigma_a": p.sigma_a().detach().double(),
            "sigma_s_prime": p.sigma_s_prime().detach().double(), "eta": 1.3}
    figs = {}
    save = report._save_fig

    def keep(fig, path):
        figs[path.name] = collisions(fig)
        save(fig, path)

    mp = pytest.MonkeyPatch()
    mp.setattr(report, "truth_maps", lambda dataset: maps)
    mp.setattr(report, "_save_fig", keep)
    try:
        report.write_report(res, data, tmp_path_factory.mktemp("report"), max_hits=2)
    finally:
        mp.undo()
    return figs


@pytest.mark.parametrize("name", ["loss.png", "holdout_hits.png", "maps.png",
                                  "per_impulse.png"])
def test_no_text_collides(figures, name):
    assert figures[name] == []
