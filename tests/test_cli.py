"""The command line: JSON output, one-line errors with exit code 2, config dump and overrides."""

from __future__ import annotations

import json
import os
import pty
import select
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from recon.cli import main
from recon.geometry import make_pose, so3_exp
from recon.io.formats.trajectory import write_tum
from recon.synthetic import SyntheticConfig, write_synthetic
from recon.types import Trajectory


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.mark.parametrize(
    ("folder", "options", "expected"),
    [
        ("7scenes-redkitchen", [], {"format": "frames", "frames": 1000, "fx": 585.0, "has_ground_truth": True}),
        (
            "sun3d-studyroom/fragment-2-rgbd-frames",
            [],
            {"format": "frames", "frames": 50, "fx": 570.342205, "has_ground_truth": True},
        ),
        ("tum-fr1-desk-9", [], {"format": "tum", "frames": 9, "fx": 517.3, "cy": 255.3, "has_ground_truth": True}),
        ("open3d-samples", [], {"format": "open3d", "frames": 5, "fx": 525.0, "has_ground_truth": False}),
        (
            "icl-livingroom1",
            ["--intrinsics", "icl-nuim"],
            {"format": "open3d", "frames": 211, "cx": 319.5, "has_ground_truth": False},
        ),
    ],
)
def test_info_json_reports_each_shared_set(capsys, shared_data: Path, folder, options, expected) -> None:
    code, out, _ = run(capsys, "info", str(shared_data / folder), "--json", *options)
    assert code == 0
    info = json.loads(out)
    for key in ("format", "frames", "width", "height", "fx", "fy", "cx", "cy", "has_ground_truth"):
        assert key in info
    assert (info["width"], info["height"]) == (640, 480)
    for key, value in expected.items():
        assert info[key] == value, key
    assert 0.5 < info["depth_median_m"] < 4.0


def _folder(tmp: Path, name: str, files: tuple[str, ...] = ()) -> Path:
    (tmp / name).mkdir()
    for file in files:
        (tmp / name / file).write_text("x")
    return tmp / name


@pytest.mark.parametrize(
    ("make_input", "needle"),
    [
        (lambda tmp: tmp / "missing", "no such file"),
        (lambda tmp: _folder(tmp, "empty"), "empty"),
        (lambda tmp: _folder(tmp, "junk", ("notes.txt",)), "layout"),
        (lambda tmp: _folder(tmp, "tum", ("rgb.txt", "depth.txt")), "rgb.txt"),
    ],
)
def test_info_bad_input_is_one_line_and_exit_2(capsys, tmp_path: Path, make_input, needle: str) -> None:
    path = make_input(tmp_path)
    code, out, err = run(capsys, "info", str(path))
    assert code == 2
    assert out == ""
    assert len(err.strip().splitlines()) == 1
    assert str(path) in err and needle in err
    assert "Traceback" not in err


def test_info_without_intrinsics_names_the_folder(capsys, shared_data: Path) -> None:
    code, _, err = run(capsys, "info", str(shared_data / "icl-livingroom1"))
    assert code == 2
    assert "icl-livingroom1" in err and "intrinsics" in err


def _trajectory(n: int, seed: int) -> Trajectory:
    rng = np.random.default_rng(seed)
    poses = [make_pose(so3_exp(rng.normal(0, 0.2, 3)), rng.normal(0, 1, 3)) for _ in range(n)]
    return Trajectory(np.arange(n) * 0.1, np.stack(poses))


def test_eval_json_of_a_shifted_copy(capsys, tmp_path: Path) -> None:
    gt = _trajectory(20, 0)
    shifted = gt.poses.copy()
    shifted[5, :3, 3] += [0.1, 0.0, 0.0]  # one pose 10 cm off: unaligned ATE RMSE = sqrt(0.01 / 20)
    write_tum(tmp_path / "gt.tum", gt)
    write_tum(tmp_path / "est.tum", Trajectory(gt.timestamps, shifted))
    code, out, _ = run(capsys, "eval", str(tmp_path / "gt.tum"), str(tmp_path / "est.tum"), "--no-align", "--json")
    assert code == 0
    result = json.loads(out)
    assert result["matched"] == 20
    assert result["ate_rmse_m"] == pytest.approx(np.sqrt(0.01 / 20))
    assert result["ate_max_m"] == pytest.approx(0.1)


def test_eval_without_common_timestamps_is_an_error(capsys, tmp_path: Path) -> None:
    gt = _trajectory(5, 0)
    write_tum(tmp_path / "gt.tum", gt)
    write_tum(tmp_path / "est.tum", Trajectory(gt.timestamps + 100.0, gt.poses))
    code, _, err = run(capsys, "eval", str(tmp_path / "gt.tum"), str(tmp_path / "est.tum"))
    assert code == 2 and "est.tum" in err


def test_eval_bad_trajectory_file_names_it(capsys, tmp_path: Path) -> None:
    (tmp_path / "gt.tum").write_text("0 1 2 3\n")
    write_tum(tmp_path / "est.tum", _trajectory(3, 1))
    code, _, err = run(capsys, "eval", str(tmp_path / "gt.tum"), str(tmp_path / "est.tum"))
    assert code == 2 and "gt.tum" in err


def test_config_dump_defaults_and_overrides(capsys, tmp_path: Path) -> None:
    code, out, _ = run(capsys, "config", "dump")
    assert code == 0 and "input:" in out and "depth_max: 0.0" in out
    override = tmp_path / "o.yaml"
    override.write_text("input:\n  depth_max: 3.5\n")
    code, out, _ = run(capsys, "config", "dump", "--config", str(override), "--set", "input.step=2")
    assert code == 0 and "depth_max: 3.5" in out and "step: 2" in out


@pytest.mark.parametrize("argv", [["--set", "input.nonsense=1"], ["--set", "input.step=abc"], ["--set", "nokey"]])
def test_config_dump_rejects_bad_overrides(capsys, argv: list[str]) -> None:
    code, _, err = run(capsys, "config", "dump", *argv)
    assert code == 2 and argv[1].split("=")[0] in err


def test_config_file_with_unknown_key_names_the_file(capsys, tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("input:\n  depht_max: 3\n")
    code, _, err = run(capsys, "config", "dump", "--config", str(bad))
    assert code == 2 and "bad.yaml" in err and "depht_max" in err


PAIRS_KEYS = [
    "pairs",
    "failed",
    "rot_acc_5",
    "rot_acc_10",
    "rot_acc_45",
    "rot_mean",
    "rot_median",
    "trans_acc_5",
    "trans_acc_10",
    "trans_acc_25",
    "trans_mean",
    "trans_median",
    "chamfer_acc_1",
    "chamfer_acc_5",
    "chamfer_acc_10",
    "chamfer_mean",
    "chamfer_median",
    "ms_median",
]


def test_pairs_json_has_the_flat_keys(capsys, shared_data: Path, tmp_path: Path) -> None:
    sequence = shared_data / "sun3d-studyroom" / "fragment-2-rgbd-frames"
    out = tmp_path / "pairs.json"
    code, stdout, _ = run(
        capsys, "pairs", str(sequence), "--method", "sift-refit", "--stride", "10", "--json", str(out)
    )
    assert code == 0 and "sift-refit" in stdout
    summary = json.loads(out.read_text())
    assert set(PAIRS_KEYS) <= set(summary)
    assert summary["pairs"] == 3  # pairs (0, 20), (10, 30), (20, 40) of 50 frames
    assert summary["rot_acc_5"] == 100.0  # SIFT + refit is reliable on this fragment at gap 20


def test_pairs_registers_unregistered_colour_as_recon_run_does(capsys, shared_data: Path) -> None:
    kitchen = str(shared_data / "7scenes-redkitchen")
    args = ["pairs", kitchen, "--method", "identity", "--stride", "300"]
    code, stdout, _ = run(capsys, *args)
    assert code == 0 and "colour registered to depth: scale 0.9" in stdout
    code, stdout, _ = run(capsys, *args, "--color-registration", "off")
    assert code == 0 and "colour registered" not in stdout
    code, _, err = run(capsys, *args, "--color-registration", "0.9,x")
    assert code == 2 and "color_registration" in err


def test_pairs_without_ground_truth_is_an_error(capsys, shared_data: Path) -> None:
    code, _, err = run(capsys, "pairs", str(shared_data / "open3d-samples"), "--method", "identity", "--gap", "2")
    assert code == 2 and "ground-truth" in err


def test_pairs_unknown_method_lists_the_names(capsys, shared_data: Path) -> None:
    code, _, err = run(capsys, "pairs", str(shared_data / "tum-fr1-desk-9"), "--method", "nope")
    assert code == 2 and "sift-refit" in err


@pytest.mark.parametrize("target", ["tum9.mcap", "tum9_folder"])
def test_convert_round_trip_keeps_frames_and_depth(capsys, shared_data: Path, tmp_path: Path, target: str) -> None:
    from recon.io import open_sequence

    source = shared_data / "tum-fr1-desk-9"
    code, _, _ = run(capsys, "convert", str(source), str(tmp_path / target))
    assert code == 0
    original, converted = open_sequence(source), open_sequence(tmp_path / target)
    assert len(converted) == len(original) and converted.intrinsics == original.intrinsics
    np.testing.assert_array_equal(converted[4].color, original[4].color)
    assert np.abs(converted[4].depth - original[4].depth).max() <= 0.0005 + 1e-6  # mm grid (MCAP) / 0.2 mm (TUM)
    np.testing.assert_allclose(converted.ground_truth.poses, original.ground_truth.poses, atol=1e-9)


def test_run_takes_the_intrinsics_its_error_asks_for(capsys, shared_data: Path, tmp_path: Path) -> None:
    """A folder without intrinsics: ``recon run`` fails naming it and ``--intrinsics``, and with
    ``--intrinsics icl-nuim`` it reconstructs, recording the preset in config.yaml."""
    folder = str(shared_data / "icl-livingroom1")
    quick = ["--set", "input.stop=6", "--set", "train.steps=0", "--set", "loops.enabled=false"]
    code, _, err = run(capsys, "run", folder, "--out", str(tmp_path / "none"), *quick)
    assert code == 2 and "icl-livingroom1" in err and "--intrinsics" in err
    code, out, _ = run(capsys, "run", folder, "--out", str(tmp_path / "run"), "--intrinsics", "icl-nuim", *quick)
    assert code == 0, out
    assert (tmp_path / "run" / "mesh.ply").is_file()
    assert "intrinsics: icl-nuim" in (tmp_path / "run" / "config.yaml").read_text()


def test_eval_with_the_sequence_reports_each_trajectorys_depth_scale(capsys, shared_data: Path, tmp_path: Path) -> None:
    """TUM's ground truth has its depth's scale; an estimate whose translations are 1.25x too long is found to
    need 1 / 1.25. Pairs farther apart than the recording is long are a one-line error."""
    from recon.io.formats.trajectory import read_trajectory

    tum = shared_data / "tum-fr1-desk-9"
    gt = read_trajectory(tum / "groundtruth.txt")
    poses = gt.poses.copy()
    poses[:, :3, 3] = poses[0, :3, 3] + 1.25 * (poses[:, :3, 3] - poses[0, :3, 3])
    write_tum(tmp_path / "long.tum", Trajectory(gt.timestamps, poses))
    args = ["eval", str(tum / "groundtruth.txt"), str(tmp_path / "long.tum"), "--sequence", str(tum), "--json"]
    code, out, _ = run(capsys, *args)
    assert code == 0
    result = json.loads(out)
    assert result["gt_depth_scale"] == pytest.approx(1.0, abs=0.03)
    assert result["est_depth_scale"] == pytest.approx(0.8, abs=0.03)
    code, _, err = run(capsys, *args, "--depth-gap", "20")
    assert code == 2 and "no frame pairs 20 apart" in err


# ------------------------------------------------------------------------------------------- the console

NOISY_RUN = textwrap.dedent(
    """
    import logging, sys
    import open3d as o3d
    import recon.pipeline

    write_report = recon.pipeline.write_report

    def noisy_write_report(*args, **kwargs):  # every invocation writes the report: chatter there each time
        o3d.io.read_point_cloud("/nonexistent/cloud.ply")  # Open3D's C++ logger: [Open3D WARNING] ...
        logging.getLogger("somelib").warning("another library's warning")
        logging.getLogger("recon.example").warning("recon's own warning")
        return write_report(*args, **kwargs)

    recon.pipeline.write_report = noisy_write_report
    from recon.cli import entry

    entry()  # the console script's own way out
    """
)


def run_in_terminal(argv: list[str], timeout: float = 300.0) -> tuple[int, str]:
    """Run ``argv`` with a pseudo-terminal as its stdout and stderr (as a user's shell does); returns the exit
    status and everything it printed."""
    main_fd, child_fd = pty.openpty()
    child = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=child_fd, stderr=child_fd, close_fds=True)
    os.close(child_fd)
    chunks = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        ready, _, _ = select.select([main_fd], [], [], 1.0)
        if not ready:
            if child.poll() is not None:
                break
            continue
        try:
            data = os.read(main_fd, 65536)
        except OSError:  # EIO: the child closed the terminal
            break
        if not data:
            break
        chunks.append(data)
    os.close(main_fd)
    code = child.wait(timeout=max(1.0, deadline - time.monotonic()))
    return code, b"".join(chunks).decode("utf-8", "replace")


def test_run_keeps_open3d_and_library_chatter_off_the_console(tmp_path: Path) -> None:
    """`recon run` in a terminal: progress bars and recon's own warning on the console, Open3D's and another
    library's lines only in RUN/recon.log; -v brings them back."""
    sequence = write_synthetic(tmp_path / "seq", SyntheticConfig(n_frames=20, width=160, height=120))
    out = tmp_path / "run"
    argv = [sys.executable, "-c", NOISY_RUN, "run", str(sequence), "--out", str(out)]
    argv += ["--set", "train.steps=0", "--set", "register.method=sift-refit"]
    code, console = run_in_terminal(argv)
    assert code == 0, console
    assert "━" in console  # rich drew its progress bars: it still saw a terminal
    assert "recon's own warning" in console and "report.html:" in console
    assert "Open3D" not in console and "Read PLY failed" not in console and "another library" not in console
    log = (out / "recon.log").read_text()
    assert "WARNING open3d: Read PLY failed: unable to open file: /nonexistent/cloud.ply" in log
    assert "WARNING somelib: another library's warning" in log and "recon's own warning" in log
    assert "DEBUG recon." in log  # recon's debug records too

    verbose = subprocess.run([*argv[:3], "-v", *argv[3:]], capture_output=True, text=True, timeout=300, check=False)
    assert verbose.returncode == 0, verbose.stderr
    assert "open3d: Read PLY failed" in verbose.stderr and "another library's warning" in verbose.stderr
    assert (out / "recon.log").read_text().count("Read PLY failed") == 2  # appended by the second invocation


def test_the_console_script_exits_with_the_commands_status(tmp_path: Path) -> None:
    missing = tmp_path / "no-such-recording"
    done = subprocess.run(
        [sys.executable, "-m", "recon.cli", "info", str(missing)], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 2
    assert str(missing) in done.stderr and len(done.stderr.strip().splitlines()) == 1


def test_an_untrusted_run_ends_with_one_warning_line(caplog: pytest.LogCaptureFixture, tmp_path: Path) -> None:
    from recon.cli import _print_run_summary
    from recon.pipeline import RunResult

    trust = {"trusted": False, "reasons": ["4 of 12 consecutive keyframe pairs could not be registered"]}
    with caplog.at_level("WARNING"):
        _print_run_summary(RunResult(tmp_path, [], {"trust": trust}))
        _print_run_summary(RunResult(tmp_path, [], {"trust": {"trusted": True, "reasons": []}}))
    lines = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert lines == [
        "this reconstruction may be wrong: 4 of 12 consecutive keyframe pairs could not be registered "
        "(report.html says more)"
    ]
