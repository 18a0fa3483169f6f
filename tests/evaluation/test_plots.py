import numpy as np
import pytest

from torchrl_skills.evaluation.metrics import ResultsTable
from torchrl_skills.evaluation.plots import plot_skill_segmentation, plot_success_curve


def test_success_curve_png(tmp_path):
    table = ResultsTable()
    for m in ("skills", "bc"):
        for seed in (0, 1, 2):
            for epoch in range(1, 4):
                table.add(method=m, task="t", seed=seed, epoch=epoch, success=min(1.0, 0.1 * epoch + 0.05 * seed))
    path = plot_success_curve(table, tmp_path / "curve.png")
    import imageio.v2 as imageio

    img = imageio.imread(path)
    assert img.ndim == 3 and img.shape[0] > 100
    with pytest.raises(ValueError, match="nothing to plot"):
        plot_success_curve({}, tmp_path / "x.png")


def test_segmentation_png_with_frames(tmp_path):
    seqs = [np.array([0, 0, 1, 1, 1, 2]), np.array([3, 3, 3])]
    frames = [np.zeros((6, 8, 8, 3), np.uint8), np.zeros((3, 3, 8, 8), np.uint8)]
    path = plot_skill_segmentation(seqs, tmp_path / "seg.png", frames=frames, titles=["a", "b"], num_skills=4)
    assert path.stat().st_size > 0
    with pytest.raises(ValueError, match="2 sequences but 1 titles"):
        plot_skill_segmentation(seqs, tmp_path / "s.png", titles=["a"])
    with pytest.raises(ValueError, match="at least one"):
        plot_skill_segmentation([], tmp_path / "s.png")


def test_segmentation_png_with_phases(tmp_path):
    import imageio.v2 as imageio

    seqs = [np.array([0, 0, 1, 1, 1, 2]), np.array([3, 3, 3])]
    phases = [np.array([0, 0, 0, 1, 1, 2]), [2, 2, 2]]
    plain = imageio.imread(plot_skill_segmentation(seqs, tmp_path / "plain.png", num_skills=4))
    path = plot_skill_segmentation(seqs, tmp_path / "seg.png", num_skills=4, phases=phases,
                                   phase_names=["reach", "grasp", "lift"])
    img = imageio.imread(path)
    assert img.ndim == 3 and img.shape[1] == plain.shape[1]
    assert img.shape[0] > plain.shape[0]  # the phase legend adds a row under the bands
    # the phase strip uses its own palette: Set2's first colour (reach) appears only when phases are drawn
    import matplotlib

    reach = np.round(np.array(matplotlib.colormaps["Set2"](0)[:3]) * 255).astype(int)
    has_reach = lambda a: bool(np.any(np.all(np.abs(a[..., :3].astype(int) - reach) <= 2, axis=-1)))  # noqa: E731
    assert has_reach(img) and not has_reach(plain)
    frames = [np.zeros((6, 8, 8, 3), np.uint8), np.zeros((3, 8, 8, 3), np.uint8)]
    assert plot_skill_segmentation(seqs, tmp_path / "f.png", frames=frames, phases=phases,
                                   phase_names={0: "reach"}).stat().st_size > 0
    with pytest.raises(ValueError, match="episode 1 has 3 skill steps but 2 phases"):
        plot_skill_segmentation(seqs, tmp_path / "x.png", phases=[phases[0], [2, 2]])
    with pytest.raises(ValueError, match="2 sequences but 1 phases"):
        plot_skill_segmentation(seqs, tmp_path / "x.png", phases=phases[:1])
