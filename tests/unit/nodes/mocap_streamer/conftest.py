"""Synthetic mocap files for the reader tests: a small humanoid BVH and a CMU-style ASF/AMC."""

from __future__ import annotations

import gzip
import textwrap
from pathlib import Path

import numpy as np
import pytest

BVH_HIERARCHY = textwrap.dedent(
    """\
    HIERARCHY
    ROOT Hips
    {
      OFFSET 3 90 -2
      CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
      JOINT Spine
      {
        OFFSET 0 10 0
        CHANNELS 3 Xrotation Yrotation Zrotation
        JOINT Chest
        {
          OFFSET 0 15 1
          CHANNELS 3 Zrotation Yrotation Xrotation
          JOINT Head
          {
            OFFSET 0 28 0
            CHANNELS 3 Yrotation Zrotation Xrotation
            End Site
            {
              OFFSET 0 18 2
            }
          }
          JOINT LeftArm
          {
            OFFSET 17 12 0
            CHANNELS 3 Zrotation Xrotation Yrotation
            JOINT LeftForeArm
            {
              OFFSET 28 0 0
              CHANNELS 1 Yrotation
              JOINT LeftHand
              {
                OFFSET 25 0 0
                CHANNELS 2 Zrotation Xrotation
                End Site
                {
                  OFFSET 15 0 0
                }
              }
            }
          }
          JOINT RightArm
          {
            OFFSET -17 12 0
            CHANNELS 3 Zrotation Xrotation Yrotation
            JOINT RightForeArm
            {
              OFFSET -28 0 0
              CHANNELS 1 Yrotation
              JOINT RightHand
              {
                OFFSET -25 0 0
                CHANNELS 2 Zrotation Xrotation
                End Site
                {
                  OFFSET -15 0 0
                }
              }
            }
          }
        }
      }
      JOINT LeftUpLeg
      {
        OFFSET 10 -5 0
        CHANNELS 3 Zrotation Xrotation Yrotation
        JOINT LeftLeg
        {
          OFFSET 0 -42 0
          CHANNELS 3 Zrotation Xrotation Yrotation
          JOINT LeftFoot
          {
            OFFSET 0 -40 0
            CHANNELS 3 Zrotation Xrotation Yrotation
            End Site
            {
              OFFSET 0 -5 14
            }
          }
        }
      }
      JOINT RightUpLeg
      {
        OFFSET -10 -5 0
        CHANNELS 3 Zrotation Xrotation Yrotation
        JOINT RightLeg
        {
          OFFSET 0 -42 0
          CHANNELS 3 Zrotation Xrotation Yrotation
          JOINT RightFoot
          {
            OFFSET 0 -40 0
            CHANNELS 3 Zrotation Xrotation Yrotation
            End Site
            {
              OFFSET 0 -5 14
            }
          }
        }
      }
    }
    """
)
"""A 14-joint humanoid in centimetres (standing height 1.66 m), with mixed channel orders."""

BVH_CHANNELS = 6 + 3 + 3 + 3 + (3 + 1 + 2) * 2 + 9 * 2


def bvh_values(frames: int, *, seed: int = 0) -> np.ndarray:
    """Random motion lines for `BVH_HIERARCHY`, (frames, BVH_CHANNELS), as `bvh_text` writes."""
    rng = np.random.default_rng(seed)
    values = rng.uniform(-60.0, 60.0, size=(frames, BVH_CHANNELS))
    values[:, :3] = np.array([5.0, 88.0, -1.0]) + rng.normal(0.0, 10.0, size=(frames, 3))
    return np.round(values, 6)


def bvh_text(values: np.ndarray, *, frame_time: str = "0.0333333", hierarchy: str = "") -> str:
    """A BVH file of `BVH_HIERARCHY` (or ``hierarchy``) with these motion lines."""
    lines = [" ".join(f"{v:.6f}" for v in row) for row in values]
    return (
        (hierarchy or BVH_HIERARCHY)
        + f"MOTION\nFrames: {len(values)}\nFrame Time: {frame_time}\n"
        + "\n".join(lines)
        + "\n"
    )


ASF_TEXT = textwrap.dedent(
    """\
    # synthetic CMU-style skeleton
    :version 1.10
    :name VICON
    :units
      mass 1.0
      length 0.45
      angle deg
    :documentation
       made for the tests
    :root
       order TX TY TZ RX RY RZ
       axis XYZ
       position 0 0 0
       orientation 0 0 0
    :bonedata
      begin
         id 1
         name lhipjoint
         direction 0.6 -0.8 0
         length 2.0
         axis 0 0 0  XYZ
      end
      begin
         id 2
         name lfemur
         direction 0.34202 -0.939693 0
         length 7.5
         axis 0 0 20  XYZ
        dof rx ry rz
        limits (-160.0 20.0)
               (-70.0 70.0)
               (-60.0 70.0)
      end
      begin
         id 3
         name ltibia
         direction 0.34202 -0.939693 0
         length 7.5
         axis 0 0 20  XYZ
        dof rx
      end
      begin
         id 4
         name lfoot
         direction 0 -0.2 0.98
         length 2.3
         axis -90 0 20  XYZ
        dof rx rz
      end
      begin
         id 5
         name rhipjoint
         direction -0.6 -0.8 0
         length 2.0
         axis 0 0 0  XYZ
      end
      begin
         id 6
         name rfemur
         direction -0.34202 -0.939693 0
         length 7.5
         axis 0 0 -20  XYZ
        dof rx ry rz
      end
      begin
         id 7
         name rtibia
         direction -0.34202 -0.939693 0
         length 7.5
         axis 0 0 -20  XYZ
        dof rx
      end
      begin
         id 8
         name rfoot
         direction 0 -0.2 0.98
         length 2.3
         axis -90 0 -20  XYZ
        dof rx rz
      end
      begin
         id 9
         name lowerback
         direction 0 1 0
         length 2.0
         axis 0 0 0  XYZ
        dof rx ry rz
      end
      begin
         id 10
         name thorax
         direction 0 1 0
         length 4.0
         axis 0 0 0  XYZ
        dof rx ry rz
      end
      begin
         id 11
         name head
         direction 0 1 0
         length 5.0
         axis 0 0 0  XYZ
        dof rx ry rz
      end
      begin
         id 12
         name lhumerus
         direction 1 0 0
         length 5.0
         axis 180 -30 -90  XYZ
        dof rx ry rz
      end
      begin
         id 13
         name lradius
         direction 1 0 0
         length 3.5
         axis 180 -30 -90  XYZ
        dof rx
      end
      begin
         id 14
         name lwrist
         direction 1 0 0
         length 1.7
         axis 0 90 90  XYZ
        dof ry
      end
      begin
         id 15
         name rhumerus
         direction -1 0 0
         length 5.0
         axis 180 30 90  XYZ
        dof rx ry rz
      end
      begin
         id 16
         name rradius
         direction -1 0 0
         length 3.5
         axis 180 30 90  XYZ
        dof rx
      end
      begin
         id 17
         name rwrist
         direction -1 0 0
         length 1.7
         axis 0 -90 -90  XYZ
        dof ry
      end
    :hierarchy
      begin
        root lhipjoint rhipjoint lowerback
        lhipjoint lfemur
        lfemur ltibia
        ltibia lfoot
        rhipjoint rfemur
        rfemur rtibia
        rtibia rfoot
        lowerback thorax
        thorax head lhumerus rhumerus
        lhumerus lradius
        lradius lwrist
        rhumerus rradius
        rradius rwrist
      end
    """
)
"""A CMU-style skeleton in CMU units (about 1.6 m), with per-bone axes and dof subsets."""

AMC_DOFS = {
    "root": 6, "lfemur": 3, "ltibia": 1, "lfoot": 2, "rfemur": 3, "rtibia": 1, "rfoot": 2,
    "lowerback": 3, "thorax": 3, "head": 3, "lhumerus": 3, "lradius": 1, "lwrist": 1,
    "rhumerus": 3, "rradius": 1, "rwrist": 1,
}


def amc_values(frames: int, *, seed: int = 0) -> dict[str, np.ndarray]:
    """Random AMC values per bone (degrees; root translation in CMU units), as written."""
    rng = np.random.default_rng(seed)
    values = {name: rng.uniform(-50.0, 50.0, size=(frames, n)) for name, n in AMC_DOFS.items()}
    values["root"][:, :3] = rng.normal([0.0, 17.0, 0.0], 2.0, size=(frames, 3))
    return {name: np.round(array, 6) for name, array in values.items()}


def amc_text(values: dict[str, np.ndarray], *, header: str = ":FULLY-SPECIFIED\n:DEGREES\n") -> str:
    """An AMC file of these values (bones in `AMC_DOFS` order)."""
    frames = len(values["root"])
    out = [header.rstrip("\n")]
    for k in range(frames):
        out.append(str(k + 1))
        for name in AMC_DOFS:
            out.append(name + " " + " ".join(f"{v:.6f}" for v in values[name][k]))
    return "\n".join(out) + "\n"


class Synthetic:
    """The synthetic files of this module, handed to tests by the `synthetic` fixture."""

    bvh_hierarchy = BVH_HIERARCHY
    bvh_channels = BVH_CHANNELS
    asf_text = ASF_TEXT
    amc_dofs = AMC_DOFS
    bvh_values = staticmethod(bvh_values)
    bvh_text = staticmethod(bvh_text)
    amc_values = staticmethod(amc_values)
    amc_text = staticmethod(amc_text)

    def __init__(self, tmp_path: Path) -> None:
        self.tmp_path = tmp_path

    def write(self, name: str, text: str, *, encoding: str = "utf-8", newline: str = "\n") -> Path:
        """Write text under tmp_path; gzip-compressed when ``name`` ends in ``.gz``."""
        path = self.tmp_path / name
        data = text.replace("\n", newline).encode(encoding)
        if name.endswith(".gz"):
            data = gzip.compress(data)
        path.write_bytes(data)
        return path


@pytest.fixture
def synthetic(tmp_path: Path) -> Synthetic:
    """Synthetic BVH and ASF/AMC text, and a writer into tmp_path."""
    return Synthetic(tmp_path)
