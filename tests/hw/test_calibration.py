"""The mocap's calibration: the offset from frames of the straight arm, and ``--calibrate`` against the NatNet twin."""

from __future__ import annotations

import itertools
import threading

import numpy as np
import pytest

from services.mocap.service import MocapSettings, run
from services.shell import main, parse_settings
from shared.errors import InputError
from shared.hw.calibration import CalibrationError, calibrate
from shared.hw.natnet_twin import NatNetTwin

STRAIGHT_MM = np.array([0.0, 0.0, -93.0])
MOCAP_MM = (12.0, 310.0, -40.0)  # the straight tip as Motive streams it, Y up
AXES = "x,-z,y"
MAPPED_MM = np.array([12.0, 40.0, 310.0])  # (x, -z, y) of it
NOISE_MM = 0.02


def test_the_offset_moves_the_mean_tip_onto_the_straight_tip() -> None:
    rng = np.random.default_rng(0)
    tips = MAPPED_MM + rng.normal(0.0, NOISE_MM, (200, 3))
    result = calibrate(tips, STRAIGHT_MM)
    np.testing.assert_allclose(result.offset_mm, STRAIGHT_MM - tips.mean(axis=0), rtol=0, atol=1e-12)
    np.testing.assert_allclose(result.mean_mm + result.offset_mm, STRAIGHT_MM, atol=1e-12)
    assert result.frames == 200 and np.all(result.spread_mm < 2 * NOISE_MM)
    assert result.option() == "--offset-mm=" + ",".join(f"{v:.4f}" for v in STRAIGHT_MM - tips.mean(axis=0))
    assert result.offset_mm[0] < 0, "the case where a value after a space would be read as an option"
    parsed = parse_settings(MocapSettings, ["--source", "natnet", result.option()])
    np.testing.assert_allclose(parsed.offset_mm, result.offset_mm, atol=5e-5)  # printed to 0.1 um


def test_a_moving_tip_too_few_frames_and_bad_arrays_are_refused() -> None:
    drifting = MAPPED_MM + np.outer(np.linspace(0.0, 3.0, 100), [1.0, 0.0, 0.0])  # 3 mm along x
    with pytest.raises(CalibrationError, match=r"the tip moved while it was measured: spread \(0\.8"):
        calibrate(drifting, STRAIGHT_MM)
    assert calibrate(drifting, STRAIGHT_MM, max_spread_mm=1.0).frames == 100
    with pytest.raises(CalibrationError, match="9 frames of the tip; at least 10"):
        calibrate(np.tile(MAPPED_MM, (9, 1)), STRAIGHT_MM)
    with pytest.raises(InputError, match="tips_mm: expected shape"):
        calibrate(np.zeros((20, 2)), STRAIGHT_MM)
    with pytest.raises(InputError, match="straight_mm: non-finite"):
        calibrate(np.tile(MAPPED_MM, (20, 1)), [0.0, np.nan, -93.0])


def settings(twin: NatNetTwin, **fields) -> MocapSettings:
    return MocapSettings(source="natnet", calibrate=True, natnet_transport="unicast", natnet_server="127.0.0.1",
                         natnet_command_port=twin.command_port, natnet_interface="127.0.0.1", natnet_axes=AXES,
                         **fields)


def test_calibrate_prints_the_offset_that_puts_the_twin_s_straight_tip_at_its_place(capsys) -> None:
    with NatNetTwin(lambda: MOCAP_MM, noise_mm=NOISE_MM, seed=1) as twin:
        assert run(settings(twin, calibrate_frames=120), threading.Event()) == 0
    printed = capsys.readouterr().out.strip()
    assert printed.startswith("--offset-mm=")
    offset = np.array([float(v) for v in printed.removeprefix("--offset-mm=").split(",")])
    # the mean of 120 noisy frames: within 4 standard errors of the true offset
    np.testing.assert_allclose(offset, STRAIGHT_MM - MAPPED_MM, atol=4 * NOISE_MM / np.sqrt(120) + 1e-4)


def test_calibrating_a_tip_that_moves_or_never_shows_fails_naming_why() -> None:
    ticks = itertools.count()
    with NatNetTwin(lambda: (MOCAP_MM[0] + 0.05 * next(ticks), *MOCAP_MM[1:])) as twin, \
            pytest.raises(CalibrationError, match="the tip moved"):  # 6 mm/s at 120 Hz
        run(settings(twin, calibrate_frames=60), threading.Event())
    with NatNetTwin(lambda: MOCAP_MM) as twin:
        twin.set_body("untracked")
        with pytest.raises(CalibrationError, match=r"no tip of rigid body 1 for 0\.3 s after 0 of 60 frames \(\d+ "
                                                   r"frames read: [1-9]\d* untracked, 0 without the body"):
            run(settings(twin, calibrate_frames=60, stale_after_s=0.3), threading.Event())


def test_a_gap_shorter_than_the_stale_time_only_delays_the_calibration(capsys) -> None:
    with NatNetTwin(lambda: MOCAP_MM) as twin:
        gap = [threading.Timer(1.2, twin.set_body, ["untracked"]), threading.Timer(1.4, twin.set_body, ["tracked"])]
        for timer in gap:
            timer.start()
        assert run(settings(twin, calibrate_frames=240, stale_after_s=1.0), threading.Event()) == 0  # 2 s of frames
        for timer in gap:
            timer.join()
    assert capsys.readouterr().out.startswith("--offset-mm=")


def test_a_stop_ends_a_calibration_without_an_offset(capsys) -> None:
    stop = threading.Event()
    stop.set()
    with NatNetTwin(lambda: MOCAP_MM) as twin:
        assert run(settings(twin), stop) == 1
    assert capsys.readouterr().out == ""


def test_only_the_natnet_source_is_calibrated(capsys) -> None:
    assert main(MocapSettings, run, ["--calibrate"]) == 2
    assert "calibrate: only the NatNet source is calibrated" in capsys.readouterr().err
    assert main(MocapSettings, run, ["--source", "natnet", "--calibrate", "--calibrate-frames", "5"]) == 2
    assert "calibrate_frames" in capsys.readouterr().err
