"""Which base-camera calibration a console starts with: the one it was given, or the one saved in its data folder
when that file says it was made on the same robot (server.calibrate_base.choose_base_calibration)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from robot.base_calibration import BaseCameraCalibration
from robot.transforms import make_transform
from server.calibrate_base import (
    SAVED_FILE,
    choose_base_calibration,
    robot_identity,
    save_keeping_previous,
    stamped,
    undo_save,
)
from server.cli import app
from server.settings import Settings


def _calibration() -> BaseCameraCalibration:
    return BaseCameraCalibration(
        T_camera_correction=make_transform(np.eye(3), np.array([0.002, -0.001, 0.003])), rms_m=0.0006, n_used=23
    )


def test_the_saved_file_records_the_robot_and_the_time(tmp_path: Path) -> None:
    settings = Settings(scene="high_tunnel", seed=4, data_dir=tmp_path)
    path = tmp_path / SAVED_FILE
    made = stamped(_calibration(), robot_identity(settings))
    made.save(path)
    loaded = BaseCameraCalibration.load(path)
    assert loaded.made_for == {"robot": "simulator", "scene": "high_tunnel", "seed": 4}
    assert loaded.made_at == made.made_at and loaded.made_at is not None and loaded.made_at.endswith("+00:00")
    assert np.allclose(loaded.T_camera_correction, made.T_camera_correction)
    # The in-process simulator is the same world as the simulator in a process of its own.
    assert robot_identity(replace(settings, backend="sim-inprocess")) == loaded.made_for


def test_a_console_starts_with_the_saved_calibration_only_on_the_world_it_was_made_in(tmp_path: Path) -> None:
    settings = Settings(seed=1, data_dir=tmp_path)
    assert choose_base_calibration(settings) == (None, None)  # nothing saved, nothing to say
    path = tmp_path / SAVED_FILE
    stamped(_calibration(), robot_identity(settings)).save(path)

    chosen, note = choose_base_calibration(settings)
    assert chosen == path and note is not None
    assert note.startswith(f"applying the saved {path}, made ") and "residual 0.6 mm" in note

    chosen, note = choose_base_calibration(replace(settings, seed=2))
    assert chosen is None and note is not None
    assert "scene base, seed 1, and this console's world is scene base, seed 2" in note
    assert f"--base-calibration {path} applies it anyway" in note
    chosen, note = choose_base_calibration(replace(settings, scene="high_tunnel"))
    assert chosen is None and note is not None and "scene high_tunnel, seed 1" in note

    chosen, note = choose_base_calibration(settings, use_saved=False)
    assert chosen is None and note == f"not applying the saved {path} (--no-saved-calibration)"

    # Given explicitly, a file is applied whatever it says, with a warning when it was made elsewhere.
    chosen, note = choose_base_calibration(replace(settings, seed=2, base_calibration=path))
    assert chosen == path and note is not None and ", although it was made in the simulated world" in note


def test_a_saved_file_that_cannot_say_where_it_was_made_is_left_alone(tmp_path: Path) -> None:
    settings = Settings(seed=1, data_dir=tmp_path)
    path = tmp_path / SAVED_FILE
    _calibration().save(path)  # as files were written before they named their robot
    chosen, note = choose_base_calibration(settings)
    assert chosen is None and note is not None and "does not say which robot it was made on" in note

    path.write_text("{not json")
    chosen, note = choose_base_calibration(settings)  # a console still starts, uncalibrated, and says why
    assert chosen is None and note is not None and note.startswith(f"not applying the saved {path}: not JSON")
    with pytest.raises(ValueError, match="not JSON"):  # given explicitly, a bad file is an error
        choose_base_calibration(replace(settings, base_calibration=path))
    result = CliRunner().invoke(app, ["serve", "--data-dir", str(tmp_path), "--base-calibration", str(path)])
    assert result.exit_code == 2 and "not JSON" in result.output
    assert not (tmp_path / "token").exists()  # ended before it wrote anything


def test_on_the_real_robot_the_saved_calibration_belongs_to_the_devices_file_as_it_was(tmp_path: Path) -> None:
    config = tmp_path / "robot.toml"
    config.write_text('[arm]\nip = "192.168.1.185"\n')
    settings = Settings(backend="hardware", scene="real", data_dir=tmp_path, hardware_config=config)
    path = tmp_path / SAVED_FILE
    stamped(_calibration(), robot_identity(settings)).save(path)
    assert choose_base_calibration(settings)[0] == path
    assert choose_base_calibration(replace(settings, backend="sim", scene="base"))[1] == (
        f"not applying the saved {path}: it was made on the real robot and this console drives the simulated robot "
        f"(--base-calibration {path} applies it anyway)"
    )
    config.write_text('[arm]\nip = "192.168.1.186"\n')  # another robot's, or the same one reconfigured
    chosen, note = choose_base_calibration(settings)
    assert chosen is None and note is not None and f"{config} is not that file now" in note


def test_a_new_calibration_keeps_the_one_it_replaces_and_undo_puts_the_folder_back(tmp_path: Path) -> None:
    path = tmp_path / SAVED_FILE
    first, second = _calibration(), replace(_calibration(), rms_m=0.0004)
    assert save_keeping_previous(first, path) is False  # nothing to replace
    assert save_keeping_previous(second, path) is True
    assert BaseCameraCalibration.load(path).rms_m == 0.0004
    assert BaseCameraCalibration.load(tmp_path / "base_camera.previous.json").rms_m == 0.0006
    undone = undo_save(path, replaced=True)
    assert undone == tmp_path / "base_camera.undone.json" and BaseCameraCalibration.load(undone).rms_m == 0.0004
    assert BaseCameraCalibration.load(path).rms_m == 0.0006 and not (tmp_path / "base_camera.previous.json").exists()
    assert undo_save(path, replaced=False) == undone and not path.exists()  # the first one taken back: no file
    with pytest.raises(FileNotFoundError, match=r"base_camera\.json is gone"):  # nothing left to take back
        undo_save(path, replaced=False)
    save_keeping_previous(first, path)
    with pytest.raises(FileNotFoundError, match=r"base_camera\.previous\.json is gone"):
        undo_save(path, replaced=True)
    assert BaseCameraCalibration.load(path).rms_m == 0.0006  # and nothing moved


def test_a_folder_that_cannot_take_the_new_file_keeps_the_old_one(tmp_path: Path) -> None:
    path = tmp_path / SAVED_FILE
    save_keeping_previous(_calibration(), path)
    before = path.read_bytes()
    (tmp_path / f".{SAVED_FILE}.new").mkdir()  # where the new file is written first: it cannot be
    with pytest.raises(OSError):
        save_keeping_previous(replace(_calibration(), rms_m=0.0004), path)
    assert path.read_bytes() == before and not (tmp_path / "base_camera.previous.json").exists()
