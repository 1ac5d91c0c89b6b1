"""MuJoCo's warnings reach Python logging, counted and rate-limited, and write no file."""

from __future__ import annotations

import logging

import mujoco
import numpy as np
import pytest

from nodes.torque_estimator import mujoco_log
from nodes.torque_estimator.model import build_body  # importing the body installs the handler

BALL = "<mujoco><worldbody><body><freejoint/><geom size='0.1'/></body></worldbody></mujoco>"


def test_warnings_are_logged_not_written(tmp_path, monkeypatch, caplog, capfd) -> None:
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(mujoco_log.WARNINGS, "_last_s", -float("inf"))
    before = mujoco_log.WARNINGS.count
    model = mujoco.MjModel.from_xml_string(BALL)
    data = mujoco.MjData(model)
    with caplog.at_level(logging.WARNING, logger=mujoco_log.__name__):
        for _ in range(5):
            data.qpos[0] = np.nan
            mujoco.mj_checkPos(model, data)  # mjWARN_BADQPOS, reported once per MjData
            with pytest.raises(ValueError, match="nan size in geom"):  # also warns "XML
                mujoco.MjModel.from_xml_string(BALL.replace("0.1", "nan"))  # contains a NaN"
    assert mujoco_log.WARNINGS.count - before == 6
    logged = [r.getMessage() for r in caplog.records if r.name == mujoco_log.__name__]
    assert len(logged) == 1 and logged[0].startswith("MuJoCo: ")  # one per LOG_EVERY_S
    assert list(tmp_path.iterdir()) == []
    assert capfd.readouterr().out == ""


def test_the_handler_is_installed_by_the_body_module() -> None:
    assert build_body is not None
    assert mujoco.get_mju_user_warning() is mujoco_log.WARNINGS


@pytest.mark.skipif(not hasattr(mujoco, "MjLogConfig"), reason="MuJoCo before MjLogConfig")
def test_the_default_log_file_is_off() -> None:
    assert not mujoco.MjLogConfig.get().logto_file
