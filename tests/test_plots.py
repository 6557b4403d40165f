"""The figure helpers: SVG + PNG at >= 150 dpi, one colour per algorithm, legends off the data."""
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from pppo_lite import plots  # noqa: E402


def _small_figure():
    fig, ax = plt.subplots(figsize=(3, 2))
    ax.plot([0, 1, 2], [0, 1, 4], label="y")
    ax.set_xlabel("x (steps)"); ax.set_ylabel("y (cost)")
    return fig


def test_save_figure_writes_svg_and_a_150_dpi_png(tmp_path):
    from PIL import Image

    fig = _small_figure()
    png = plots.save_figure(fig, "small", folder=tmp_path)
    svg = tmp_path / "small.svg"
    assert png == tmp_path / "small.png" and png.exists() and svg.exists()
    assert svg.read_text().lstrip().startswith("<?xml") and "<svg" in svg.read_text()
    with Image.open(png) as im:                     # an independent reader of the resolution
        dpi = im.info["dpi"]
        width, height = im.size
    assert min(dpi) >= 149.5 and plots.png_dpi(png) == pytest.approx(dpi, abs=0.5)
    assert width >= 3 * 150 * 0.8 and height >= 2 * 150 * 0.8   # 3 x 2 inches, tight box
    plt.close(fig)


def test_save_figure_is_byte_for_byte_reproducible_and_refuses_low_dpi(tmp_path):
    fig = _small_figure()
    a = plots.save_figure(fig, "same", folder=tmp_path / "a")
    b = plots.save_figure(fig, "same", folder=tmp_path / "b")
    assert a.read_bytes() == b.read_bytes()
    assert (tmp_path / "a" / "same.svg").read_bytes() == (tmp_path / "b" / "same.svg").read_bytes()
    with pytest.raises(ValueError, match="150 dpi"):
        plots.save_figure(fig, "low", dpi=100, folder=tmp_path)
    with pytest.raises(ValueError, match="bare figure name"):
        plots.save_figure(fig, "x.png", folder=tmp_path)
    plt.close(fig)


def test_png_dpi_reads_the_phys_chunk_and_refuses_a_png_without_one(tmp_path):
    from PIL import Image

    Image.new("RGB", (4, 4)).save(tmp_path / "bare.png")
    with pytest.raises(ValueError, match="pHYs"):
        plots.png_dpi(tmp_path / "bare.png")
    Image.new("RGB", (4, 4)).save(tmp_path / "300.png", dpi=(300, 300))
    assert plots.png_dpi(tmp_path / "300.png") == pytest.approx((300, 300), abs=0.5)


def test_one_distinct_colour_per_algorithm():
    names = {"cpo", "pppo", "random", "ppo", "a2c", "pg", "dqn", "sdqn", "lagrangian"}
    assert names <= set(plots.COLORS) and names <= set(plots.LABELS)
    assert len(set(plots.COLORS.values())) == len(plots.COLORS)


def test_legend_outside_puts_the_legend_off_the_axes(tmp_path):
    fig = _small_figure()
    ax = fig.axes[0]
    leg = plots.legend_outside(ax)
    fig.canvas.draw()
    box, frame = leg.get_window_extent(), ax.get_window_extent()
    assert box.x0 >= frame.x1                       # right of the data area
    fig2 = _small_figure()
    leg2 = plots.legend_outside(fig2, "below")
    fig2.canvas.draw()
    assert leg2.get_window_extent().y1 <= fig2.axes[0].get_window_extent().y0
    plt.close(fig); plt.close(fig2)


def test_mean_se_band_is_one_standard_error():
    fig, ax = plt.subplots()
    ys = [np.array([0.0, 2.0]), np.array([2.0, 4.0]), np.array([4.0, 6.0])]
    line = plots.plot_mean_se(ax, np.array([0.0, 1.0]), ys, "m")
    np.testing.assert_allclose(line.get_ydata(), [2.0, 4.0])
    band = ax.collections[0].get_paths()[0].vertices[:, 1]
    se = 2.0 / np.sqrt(3)                           # sd (ddof 1) of (0, 2, 4) is 2
    assert band.min() == pytest.approx(2.0 - se) and band.max() == pytest.approx(4.0 + se)
    plt.close(fig)


def test_markdown_table_renders_rows():
    md = plots.markdown_table([{"algo": "cpo", "x": 0.123456, "p": {"delta": 0.05}}],
                              ["algo", "x", "p"])
    assert md.data.splitlines()[0] == "| algo | x | p |"
    assert "| cpo | 0.123 | delta=0.05 |" in md.data
