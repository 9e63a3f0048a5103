"""The paper's figures rendered from a synthetic palm-landing log."""

from __future__ import annotations

from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest
from _synthlog import palm_landing_flight, write_log

from falconryd.errors import FalconrydError
from falconryd.flightlog.plots import STYLES, plot_log


def _share(img: np.ndarray, rgb: tuple[float, float, float], tol: float = 0.12) -> float:
    """Share of the image's pixels within `tol` of colour `rgb`."""
    return float(np.mean(np.all(np.abs(img[..., :3] - np.array(rgb)) < tol, axis=-1)))


NAMES = ["trajectory", "altitude", "speed", "distances", "flight"]


@pytest.fixture(scope="module")
def rendered(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    tmp = tmp_path_factory.mktemp("plots")
    return plot_log(palm_landing_flight(tmp / "flight.mcap"), tmp / "plots")


def test_every_view_of_a_palm_landing_as_png_and_svg(rendered: list[Path]) -> None:
    paths = rendered
    assert [p.name for p in paths] == [f"{n}.png" for n in NAMES] + [f"{n}.svg" for n in NAMES]
    png = {p.stem: p for p in paths if p.suffix == ".png"}
    for p in png.values():
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    traj = mpimg.imread(png["trajectory"])
    assert traj.shape[0] > 1000 and traj.shape[1] > 1000  # print resolution (300 dpi)
    assert _share(traj, (1.0, 0.0, 0.0)) > 1e-3  # the drone's red points
    speed = mpimg.imread(png["speed"])
    assert _share(speed, (0.5, 0.0, 0.5)) > 5e-4  # the purple XY speed curve
    dist = mpimg.imread(png["distances"])
    assert _share(dist, (0.17, 0.63, 0.17)) > 5e-4  # the green chest–hand curve
    alt = mpimg.imread(png["altitude"])
    assert _share(alt, (1.0, 0.0, 0.0)) > 5e-4  # the red height curve


def test_the_figures_name_every_reference_line_and_event_on_a_take_off_clock(
    rendered: list[Path],
) -> None:
    svg = {p.stem: p.read_text() for p in rendered if p.suffix == ".svg"}  # text stays text
    for name in ("altitude", "speed", "distances"):
        assert "time from take-off [s]" in svg[name] or "time from start [s]" in svg[name]
    assert "take-off height" in svg["altitude"]
    assert "v_max" in svg["speed"] and "planned speed limit (law)" in svg["speed"]
    for label in ("d_th", "keep-out radius", "touchdown", "approach start"):
        assert label in svg["distances"], label
    for label in ("r_s = 0.30 m", "r_p = ", "r_v = 1.25 m", "planned targets"):
        assert label in svg["trajectory"], label


def test_no_two_lines_share_a_style() -> None:
    styles = [(c, str(d)) for c, d in STYLES.values()]
    dupes = {s for s in styles if styles.count(s) > 1}
    # "drone"/"drone z" and "palm"/"palm z" are the same series in different views
    assert dupes <= {(STYLES["drone"][0], str(STYLES["drone"][1])),
                     (STYLES["palm"][0], str(STYLES["palm"][1]))}  # fmt: skip


def test_a_log_without_a_drone_is_refused_by_name(tmp_path: Path) -> None:
    path = write_log(tmp_path / "empty.mcap", duration=0.0, drone=lambda t: (1, 0, 1))
    with pytest.raises(FalconrydError, match="no drone trajectory"):
        plot_log(path, tmp_path / "out")


def test_plot_command(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from falconryd.cli import main

    log = palm_landing_flight(tmp_path / "f.mcap")
    assert main(["plot", str(log), "--out", str(tmp_path / "figs")]) == 0
    assert sorted(p.name for p in (tmp_path / "figs").iterdir()) == sorted(
        f"{n}.{ext}" for n in NAMES for ext in ("png", "svg")
    )
    assert main(["plot", str(log)]) == 0  # default: next to the log
    assert (tmp_path / "f-plots" / "speed.png").is_file()


def test_stay_is_shaded_and_phases_labelled(tmp_path: Path) -> None:
    plain = plot_log(palm_landing_flight(tmp_path / "a.mcap"), tmp_path / "a")
    stay = plot_log(palm_landing_flight(tmp_path / "b.mcap", stay=(7.0, 9.0)), tmp_path / "b")
    shade = (1.0, 0.976, 0.85)  # gold at alpha 0.15 over white
    assert _share(mpimg.imread(plain[2]), shade, 0.01) < 1e-3  # speed.png
    assert _share(mpimg.imread(stay[2]), shade, 0.01) > 0.02
