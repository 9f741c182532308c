"""save_figure writes a PNG into a new folder and closes the figure."""
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from genie4d_core.viz.mpl import save_figure


def test_save_figure_writes_png_and_closes(tmp_path):
    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    p = save_figure(fig, tmp_path / "new" / "f.png", dpi=50)
    assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not plt.fignum_exists(fig.number)
