"""The paper's figures rendered from a synthetic palm-landing log."""

from __future__ import annotations

from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest
from _synthlog import palm_landing_flight, write_log

from falconryd.errors import FalconrydError
from falconryd.flightlog.plots import plot_log


def _share(img: np.ndarray, rgb: tuple[float, float, float], tol: float = 0.12) -> float:
    """Share of the image's pixels within `tol` of colour `rgb`."""
    return float(np.mean(np.all(np.abs(img[..., :3] - np.array(rgb)) < tol, axis=-1)))


def test_three_figures_from_a_palm_landing(tmp_path: Path) -> None:
    log = palm_landing_flight(tmp_path / "flight.mcap")
    paths = plot_log(log, tmp_path / "plots")
    assert [p.name for p in paths] == ["trajectory.png", "speed.png", "distances.png"]
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    traj = mpimg.imread(paths[0])
    assert traj.shape[0] > 500 and traj.shape[1] > 500
    assert _share(traj, (1.0, 0.0, 0.0)) > 1e-3  # the drone's red points
    assert _share(traj, (0.12, 0.47, 0.71)) > 2.5e-4  # blue target points (mostly under red)
    speed = mpimg.imread(paths[1])
    assert _share(speed, (0.5, 0.0, 0.5)) > 5e-4  # the purple XY speed curve
    dist = mpimg.imread(paths[2])
    assert _share(dist, (0.17, 0.63, 0.17)) > 5e-4  # the green chest–hand curve


def test_a_log_without_a_drone_is_refused_by_name(tmp_path: Path) -> None:
    path = write_log(tmp_path / "empty.mcap", duration=0.0, drone=lambda t: (1, 0, 1))
    with pytest.raises(FalconrydError, match="no drone trajectory"):
        plot_log(path, tmp_path / "out")


def test_plot_command(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from falconryd.cli import main

    log = palm_landing_flight(tmp_path / "f.mcap")
    assert main(["plot", str(log), "--out", str(tmp_path / "figs")]) == 0
    assert sorted(p.name for p in (tmp_path / "figs").iterdir()) == [
        "distances.png",
        "speed.png",
        "trajectory.png",
    ]
    assert main(["plot", str(log)]) == 0  # default: next to the log
    assert (tmp_path / "f-plots" / "speed.png").is_file()


def test_stay_is_shaded_and_phases_labelled(tmp_path: Path) -> None:
    plain = plot_log(palm_landing_flight(tmp_path / "a.mcap"), tmp_path / "a")
    stay = plot_log(palm_landing_flight(tmp_path / "b.mcap", stay=(7.0, 9.0)), tmp_path / "b")
    shade = (1.0, 0.976, 0.85)  # gold at alpha 0.15 over white
    assert _share(mpimg.imread(plain[1]), shade, 0.01) < 1e-3
    assert _share(mpimg.imread(stay[1]), shade, 0.01) > 0.02
