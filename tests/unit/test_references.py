"""Reference trajectories and reference files."""

import contextlib
import math
import os
import threading

import numpy as np
import pytest

from shared import reference_files, references
from shared.errors import InputError
from shared.metrics import rmse_mm
from shared.reference_files import by_name, from_csv
from shared.references import check_workspace, circle, multistep, preview, ramp_and_hold_poses


def test_circle(params):
    ref = circle(params)
    assert ref.shape == (200, 3)
    assert np.hypot(ref[:, 0], ref[:, 1]) == pytest.approx(np.full(200, 34.68), abs=0.01)
    assert ref[:, 2] == pytest.approx(np.full(200, -83.73), abs=0.01)
    assert np.array_equal(ref[144], ref[0]) and np.array_equal(ref[199], ref[55])
    assert math.atan2(ref[36, 1], ref[36, 0]) == pytest.approx(math.pi / 2)


def test_multistep_segments(params):
    ref = multistep(params)
    for start, (theta_deg, g_deg) in zip(range(0, 200, 40), [(15, 20), (30, 40), (45, 60), (30, 40), (15, 20)],
                                         strict=True):
        seg = ref[start:start + 40]
        assert np.ptp(seg, axis=0).max() == 0.0
        x, y, z = seg[0]
        assert math.degrees(math.atan2(y, x)) == pytest.approx(g_deg)
        assert math.degrees(2 * math.atan2(math.hypot(x, y), -z)) == pytest.approx(theta_deg)


def test_ramp_and_hold_breakpoints():
    t, theta, g = ramp_and_hold_poses()
    assert len(t) == 1200 and t[0] == 0.25 and t[-1] == 300.0
    at = {float(k): i for i, k in enumerate(t)}
    assert math.degrees(theta[at[15.0]]) == pytest.approx(40.0)
    assert math.degrees(theta[at[270.0]]) == pytest.approx(75.0)
    assert math.degrees(g[at[45.0]]) == pytest.approx(250.0)  # halfway 320 -> 180
    assert math.degrees(theta.max()) == pytest.approx(75.0)


def test_preview_pads_with_the_last_sample(params):
    ref = circle(params)
    window = preview(ref, 190, 25)
    assert np.array_equal(window[:10], ref[190:200])
    assert np.array_equal(window[10:], np.tile(ref[-1], (15, 1)))


def test_file_reference(tmp_path, params):
    good = tmp_path / "ref.csv"
    rows = circle(params, 10)
    good.write_text("x_mm,y_mm,z_mm\n" + "\n".join(",".join(f"{v:.9f}" for v in r) for r in rows))
    assert np.allclose(by_name(f"file:{good}", params), rows, atol=1e-8)
    bad = tmp_path / "bad.csv"
    bad.write_text("x_mm,y_mm,z_mm\n0,0,-93\n80,0,-20\n")
    with pytest.raises(InputError, match=r"bad.csv line 3: \[80.0, 0.0, -20.0\] mm is outside the workspace"):
        by_name(f"file:{bad}", params)
    missing = tmp_path / "cols.csv"
    missing.write_text("x,y,z\n0,0,-93\n")
    with pytest.raises(InputError, match="missing column.* in the header 'x,y,z'"):
        by_name(f"file:{missing}", params)
    twice = tmp_path / "twice.csv"
    twice.write_text("x_mm,y_mm,z_mm,x_mm\n0,0,-93,5\n")  # a reader keeping the last x_mm would use 5
    with pytest.raises(InputError, match="the header names x_mm twice"):
        by_name(f"file:{twice}", params)
    plain = tmp_path / "plain.csv"
    plain.write_text("x_mm,y_mm,z_mm\n.5, -0.5 ,-93.0\n+1e-3,0,-9.3E1\n")  # what spreadsheets write
    assert np.allclose(by_name(f"file:{plain}", params), [[0.5, -0.5, -93.0], [1e-3, 0.0, -93.0]])
    with pytest.raises(InputError, match="cannot read"):
        by_name(f"file:{tmp_path / 'nope.csv'}", params)
    with pytest.raises(InputError, match="unknown reference"):
        by_name("square", params)
    excel = tmp_path / "excel.csv"  # "CSV UTF-8" as a spreadsheet writes it: a byte-order mark first
    excel.write_bytes(b"\xef\xbb\xbf" + good.read_bytes())
    assert np.allclose(by_name(f"file:{excel}", params), rows, atol=1e-8)
    wide = tmp_path / "wide.csv"
    wide.write_text("x_mm,y_mm,z_mm\n0,0,-93,5\n")
    with pytest.raises(InputError, match="line 2.*4 fields"):
        by_name(f"file:{wide}", params)
    short = tmp_path / "short.csv"
    short.write_text("x_mm,y_mm,z_mm\n0,0,-93\n0,0\n")
    with pytest.raises(InputError, match="line 3: 2 fields, the header names 3"):
        by_name(f"file:{short}", params)
    binary = tmp_path / "binary.csv"
    binary.write_bytes(b"x_mm,y_mm,z_mm\n\xff\xfe\x00,0,0\n")
    with pytest.raises(InputError, match="not a UTF-8 CSV"):
        by_name(f"file:{binary}", params)


@pytest.mark.parametrize(("row", "needle"), [
    ("0,nan,-93", "line 3: y_mm is nan, not a finite number"),
    ("0,0,-inf", "line 3: z_mm is -inf, not a finite number"),
    ("1e300,0,-93", "line 3: [1e+300, 0.0, -93.0] mm is outside the workspace"),
    ("1_0,0,-93", "line 3: not a number in"),  # Python's float() reads 10
    ("0x1,0,-93", "line 3: not a number in"),
])
def test_every_bad_value_of_a_reference_file_is_named_by_its_line(tmp_path, params, recwarn, row, needle):
    path = tmp_path / "ref.csv"
    path.write_text(f"x_mm,y_mm,z_mm\n0,0,-93\n{row}\n0,0,-93\n")
    with pytest.raises(InputError) as info:
        from_csv(path, params)
    assert str(info.value) == f"{path} {needle}" or str(info.value).startswith(f"{path} {needle} ")
    assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)]  # no numpy overflow noise


def test_a_blank_line_inside_a_reference_file_is_named_not_skipped(tmp_path, params):
    path = tmp_path / "gap.csv"
    path.write_text("x_mm,y_mm,z_mm\n0,0,-93\n\n0,0,-93\n\n")  # one blank line inside, one at the end
    with pytest.raises(InputError, match=r"gap.csv line 3: blank line"):
        from_csv(path, params)
    path.write_text("x_mm,y_mm,z_mm\n0,0,-93\n0,0,-93\n\n")  # a trailing one ends no step early
    assert from_csv(path, params).shape == (2, 3)


def test_a_reference_is_not_read_from_a_pipe_or_a_device(tmp_path, params):
    fifo = tmp_path / "ref.csv"
    os.mkfifo(fifo)

    def write() -> None:  # a good file's content, had the reader opened the pipe
        with contextlib.suppress(BrokenPipeError), open(fifo, "w") as handle:
            handle.write("x_mm,y_mm,z_mm\n0,0,-93\n")

    writer = threading.Thread(target=write, daemon=True)
    writer.start()
    try:
        with pytest.raises(InputError, match="not a regular file"):
            by_name(f"file:{fifo}", params)
        with pytest.raises(InputError, match="not a regular file"):  # endless: would fill the memory
            by_name("file:/dev/zero", params)
    finally:
        os.close(os.open(fifo, os.O_RDONLY | os.O_NONBLOCK))  # lets the writer's open return
        writer.join(5)


def test_references_longer_than_the_limit_are_refused(tmp_path, params, monkeypatch):
    monkeypatch.setattr(references, "MAX_EPISODE_STEPS", 5)
    monkeypatch.setattr(reference_files, "MAX_EPISODE_STEPS", 5)
    assert len(circle(params, 5)) == 5
    with pytest.raises(InputError, match="steps: at most 5 samples, got 6"):
        circle(params, 6)
    with pytest.raises(InputError, match="steps"):
        multistep(params, 6)
    long = tmp_path / "long.csv"
    long.write_text("x_mm,y_mm,z_mm\n" + "0,0,-93\n" * 6)
    with pytest.raises(InputError, match="more than 5 rows"):
        by_name(f"file:{long}", params)
    long.write_text("x_mm,y_mm,z_mm\n" + "0,0,-93\n" * 5)
    assert len(by_name(f"file:{long}", params)) == 5


@pytest.mark.parametrize("build, field", [(lambda p: circle(p, 0), "steps"), (lambda p: circle(p, -3), "steps"),
                                          (lambda p: circle(p, 10, period=0), "period"),
                                          (lambda p: multistep(p, 0), "steps")])
def test_empty_references_and_zero_periods_are_refused(params, build, field):
    with pytest.raises(InputError, match=field):
        build(params)


def test_workspace_check_takes_lists_and_refuses_other_shapes(params):
    assert check_workspace(circle(params, 3).tolist(), params).shape == (3, 3)
    for bad in ([], [[1.0, 2.0]], "circle"):
        with pytest.raises(InputError, match="reference"):
            check_workspace(bad, params)


@pytest.mark.parametrize("window", [0, -5])
def test_rmse_window_must_hold_a_step(window):
    with pytest.raises(InputError, match="window"):
        rmse_mm(np.zeros((10, 3)), np.ones((10, 3)), window)


def test_multistep_holds_its_last_level_past_200_steps(params):
    ref = multistep(params, 260)
    assert np.array_equal(ref[:200], multistep(params))
    assert np.ptp(ref[160:], axis=0).max() == 0.0  # (15, 20) deg from step 160 on, not round again


def test_references_beyond_the_bending_limit_are_refused(params):
    check_workspace(circle(params, 10, theta_rad=math.radians(59.0)), params)
    with pytest.raises(InputError, match=r"bending 65\.0 deg, max 60") as info:
        check_workspace(circle(params, 10, theta_rad=math.radians(65.0)), params)
    assert info.value.field == "reference row 0"


def test_a_file_name_the_system_refuses_is_an_input_error(params):
    with pytest.raises(InputError, match="a file name cannot hold a NUL byte"):
        by_name("file:a\x00b.csv", params)
    with pytest.raises(InputError, match=r"^reference: a file name of 5004 characters, longer than any") as info:
        by_name("file:" + "x" * 5000 + ".csv", params)
    assert len(str(info.value)) < 200  # an error reply, not 10 kB of the name twice
