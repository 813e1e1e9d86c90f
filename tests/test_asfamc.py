"""CMU ASF/AMC reading: structure, units, dof order, the cross-check against the BVH of the same
take, malformed-file errors, and the CLI on AMC input."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gateway.cli import main
from gateway.errors import FormatError
from gateway.formats import read_bvh, read_motion
from gateway.formats.asfamc import bone_end_joints, read_amc, read_asf
from gateway.skeleton.kinematics import (
    bake_axes,
    forward_kinematics,
    global_transforms,
    local_rotations,
    own_bone_positions,
)
from gateway.skeleton.model import CMU_UNIT_CM, Motion

CMU_FPS = 60.0  # subject 60's salsa takes


@pytest.fixture
def asf(fixtures):
    return read_asf(fixtures / "60.asf")


@pytest.fixture
def amc(fixtures, asf):
    return read_amc(fixtures / "60_01_short.amc", asf, fps=CMU_FPS)


def _text(path) -> str:
    return path.read_bytes().decode("latin-1")


def _write(tmp_path, name: str, text: str):
    path = tmp_path / name
    path.write_bytes(text.encode("latin-1"))
    return path


def test_asf_skeleton_structure(asf):
    assert len(asf.real_joints) == 31 and len(asf.end_sites) == 5 + 2
    assert asf.unit_cm == pytest.approx(CMU_UNIT_CM)
    root = asf.joints[0]
    assert root.name == "root" and root.channels == (
        "Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation")
    # Acclaim lists dofs in the order they are applied: rx ry rz is R = Rz·Ry·Rx.
    assert asf.joints[asf.index("lfemur")].channels == ("Zrotation", "Yrotation", "Xrotation")
    assert asf.joints[asf.index("lfoot")].channels == ("Zrotation", "Xrotation")
    assert asf.joints[asf.index("lhipjoint")].channels == ()
    assert asf.joints[asf.index("lhipjoint")].axis is None  # never rotates: no frame kept
    # Joint X sits at the start of bone X: ltibia is offset by lfemur's direction × length.
    expected = 7.31159 * np.array([0.34202, -0.939693, 0.0])
    np.testing.assert_allclose(asf.joints[asf.index("ltibia")].offset, expected)
    assert asf.joints[asf.index("lhipjoint")].offset == (0.0, 0.0, 0.0)
    ltoes_end = asf.joints[asf.index("ltoes_end")]
    assert ltoes_end.is_end_site and asf.joints[ltoes_end.parent].name == "ltoes"
    np.testing.assert_allclose(asf.joints[asf.index("lfemur")].axis,
                               Rotation.from_euler("z", 20, degrees=True).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(asf.limits["lfemur"], [[-160, 20], [-70, 70], [-60, 70]])


def test_amc_values_land_in_their_channels(amc):
    assert amc.frames == 240 and amc.fps == pytest.approx(CMU_FPS)
    assert amc.unit_cm == pytest.approx(CMU_UNIT_CM) and amc.meta["first_frame"] == 1
    # File line: "lfemur -5.27123 0.445746 -14.6181" (rx ry rz) -> channels rz ry rx.
    np.testing.assert_allclose(amc.joint_channels("lfemur")[0], [-14.6181, 0.445746, -5.27123])
    np.testing.assert_allclose(amc.joint_channels("root")[0],
                               [-12.5512, 17.49, -0.592794, -103.168, 86.4703, -95.4829])
    np.testing.assert_allclose(amc.joint_channels("lfoot")[0], [0.104182, -24.9424])  # rx rz


def test_local_rotation_is_axis_conjugated_zyx_product(amc):
    """Independently of the channel bookkeeping: local = C · Rz·Ry·Rx · Cᵀ, as CMU's viewer."""
    j = amc.skeleton.index("lfemur")
    rx, ry, rz = -5.27123, 0.445746, -14.6181
    c = Rotation.from_euler("z", 20, degrees=True).as_matrix()
    r = Rotation.from_euler("xyz", [rx, ry, rz], degrees=True).as_matrix()  # extrinsic
    np.testing.assert_allclose(local_rotations(amc.skeleton, amc.channels[:1])[0, j],
                               c @ r @ c.T, atol=1e-12)


def test_lf_and_crlf_lines_read_the_same(fixtures, tmp_path, amc):
    asf_lf = _write(tmp_path, "60.asf", _text(fixtures / "60.asf").replace("\r\n", "\n"))
    amc_lf = _write(tmp_path, "60_01.amc",
                    _text(fixtures / "60_01_short.amc").replace("\r\n", "\n"))
    assert b"\r" in (fixtures / "60.asf").read_bytes()
    again = read_amc(amc_lf, read_asf(asf_lf), fps=CMU_FPS)
    np.testing.assert_array_equal(again.channels, amc.channels)


def test_length_unit_scales_unit_cm(fixtures, tmp_path):
    text = _text(fixtures / "60.asf").replace("length 0.45", "length 0.9")
    assert read_asf(_write(tmp_path, "s.asf", text)).unit_cm == pytest.approx(CMU_UNIT_CM / 2)


def _amc_lines(text: str):
    return text.replace("\r\n", "\n").split("\n")


def test_radians_give_the_same_motion(fixtures, tmp_path, amc):
    asf_text = _text(fixtures / "60.asf").replace("angle deg", "angle rad")

    def axis_to_rad(m: re.Match) -> str:
        values = [float(np.radians(float(v))) for v in m.group(2).split()]
        return m.group(1) + " ".join(repr(v) for v in values) + " " + m.group(3)

    asf_text = re.sub(r"(axis\s+)([-\d.e+ ]+?)\s+(XYZ)", axis_to_rad, asf_text)
    out = []
    for line in _amc_lines(_text(fixtures / "60_01_short.amc")):
        tokens = line.split()
        if line == ":DEGREES":
            out.append(":RADIANS")
        elif len(tokens) > 1 and not line.startswith("#"):
            values = [float(v) for v in tokens[1:]]
            first = 3 if tokens[0] == "root" else 0
            values[first:] = np.radians(values[first:])
            out.append(" ".join([tokens[0]] + [repr(float(v)) for v in values]))
        else:
            out.append(line)
    rad = read_amc(_write(tmp_path, "r.amc", "\n".join(out)),
                   read_asf(_write(tmp_path, "r.asf", asf_text)), fps=CMU_FPS)
    np.testing.assert_allclose(rad.channels, amc.channels, rtol=1e-12, atol=1e-12)


def test_root_order_decides_the_amc_columns(fixtures, tmp_path, amc):
    asf_text = _text(fixtures / "60.asf").replace("order TX TY TZ RX RY RZ",
                                                  "order RX RY RZ TX TY TZ")
    out = []
    for line in _amc_lines(_text(fixtures / "60_01_short.amc")):
        tokens = line.split()
        if tokens and tokens[0] == "root":
            tokens = ["root"] + tokens[4:7] + tokens[1:4]
            line = " ".join(tokens)
        out.append(line)
    moved = read_amc(_write(tmp_path, "m.amc", "\n".join(out)),
                     read_asf(_write(tmp_path, "m.asf", asf_text)), fps=CMU_FPS)
    np.testing.assert_array_equal(moved.channels, amc.channels)


# -- the cross-check with the BVH conversion of the same take ---------------------------------

def _cross_check(amc: Motion, bvh: Motion) -> tuple[float, float]:
    """Max and mean per-joint distance in mm, every joint and end site matched by name."""
    assert amc.frames == bvh.frames
    assert amc.fps == pytest.approx(bvh.fps, rel=1e-4)
    names = bvh.skeleton.names
    assert sorted(names) == sorted(amc.skeleton.names)
    idx = [amc.skeleton.index(n) for n in names]
    # Same world rotation per bone, frame for frame (the BVH prints 6 decimals).
    rot_asf = global_transforms(amc.skeleton, amc.channels)[0][:, idx]
    rot_bvh = global_transforms(bvh.skeleton, bvh.channels)[0]
    np.testing.assert_allclose(rot_bvh, rot_asf, atol=1e-5)
    # The BVH's joint X is the end of bone X, turned by its own rotation (see asfamc's module
    # docstring): with that reading every joint and end site lands on the ASF's.
    ends = bone_end_joints(amc.skeleton)
    fixed = own_bone_positions(bvh.skeleton, bvh.channels)
    at_ends = [ends.get(n, amc.skeleton.index(n)) for n in names]
    dist_mm = np.linalg.norm(forward_kinematics(amc)[:, at_ends] - fixed,
                             axis=-1) * CMU_UNIT_CM * 10
    # Plain BVH kinematics of the same file does not (one joint of rotation is missing).
    real = [n for n in names if n in ends]
    raw = forward_kinematics(bvh)[:, [bvh.skeleton.index(n) for n in real]]
    raw_mm = np.linalg.norm(forward_kinematics(amc)[:, [ends[n] for n in real]] - raw,
                            axis=-1) * CMU_UNIT_CM * 10
    assert raw_mm.max() > 100.0
    return float(dist_mm.max()), float(dist_mm.mean())


def test_amc_agrees_with_the_bvh_of_the_same_take(fixtures, amc):
    bvh = read_bvh(fixtures / "cmu_60_01_short.bvh")
    worst, mean = _cross_check(amc, bvh)
    assert worst < 0.5, f"max {worst:.4f} mm, mean {mean:.4f} mm"


def test_full_take_agrees_with_its_bvh(shared_data):
    folder = shared_data / "cmu-original"
    amc = read_amc(folder / "60_01.amc", read_asf(folder / "60.asf"), fps=CMU_FPS)
    worst, mean = _cross_check(amc, read_bvh(folder / "cmu_60_01.bvh"))
    assert amc.frames == 2242
    assert worst < 0.5, f"max {worst:.4f} mm, mean {mean:.4f} mm"


def test_bone_end_joints(asf):
    ends = bone_end_joints(asf)
    assert asf.names[ends["lfemur"]] == "ltibia"
    assert asf.names[ends["ltoes"]] == "ltoes_end"
    assert asf.names[ends["thorax"]] in ("lowerneck", "lclavicle", "rclavicle")
    assert ends["root"] == 0


# -- malformed files ----------------------------------------------------------------------------

def _edit_amc(fixtures, tmp_path, old: str, new: str):
    text = _text(fixtures / "60_01_short.amc")
    assert old in text
    return _write(tmp_path, "bad.amc", text.replace(old, new, 1))


def _line_of(path, needle: str, whole: bool = False) -> int:
    for n, line in enumerate(_text(path).splitlines(), start=1):
        if (line.strip() == needle) if whole else (needle in line):
            return n
    raise AssertionError(needle)


@pytest.mark.parametrize("old, new, needle, expect", [
    ("ltibia 15.2817", "lknee 15.2817", "lknee", "not in the ASF"),
    ("ltibia 15.2817", "ltibia 15.2817 1.0", "ltibia 15.2817 1.0", "expected 1 values"),
    ("rthumb -0.197143 -18.7545", "rthumb -0.197143", "rthumb -0.197143", "expected 2 values"),
    ("ltibia 15.2817", "ltibia fifteen", "ltibia fifteen", "expected numbers"),
    ("ltibia 15.2817", "ltibia nan", "ltibia nan", "finite"),
    ("ltibia 15.2817", "lhipjoint 1 2 3", "lhipjoint 1 2 3", "has no dofs"),
])
def test_amc_value_errors(fixtures, tmp_path, asf, old, new, needle, expect):
    path = _edit_amc(fixtures, tmp_path, old, new)
    with pytest.raises(FormatError) as err:
        read_amc(path, asf)
    assert err.value.line == _line_of(path, needle)
    assert expect in str(err.value) and str(path) in str(err.value)


def test_truncated_last_frame(fixtures, tmp_path, asf):
    lines = _text(fixtures / "60_01_short.amc").split("\r\n")
    lines = [ln for ln in lines if ln]
    path = _write(tmp_path, "cut.amc", "\r\n".join(lines[:-5]) + "\r\n")
    with pytest.raises(FormatError) as err:
        read_amc(path, asf)
    assert "frame 240 is truncated" in str(err.value) and "lfemur" in str(err.value)
    assert err.value.line == _line_of(path, "240", whole=True)
    assert f"ends at line {len(lines) - 5}" in str(err.value)


def test_frame_numbers_must_follow_each_other(fixtures, tmp_path, asf):
    path = _edit_amc(fixtures, tmp_path, "\r\n7\r\n", "\r\n8\r\n")
    with pytest.raises(FormatError, match="expected frame 7"):
        read_amc(path, asf)


def test_unknown_amc_header(fixtures, tmp_path, asf):
    path = _edit_amc(fixtures, tmp_path, ":DEGREES", ":GRADIANS")
    with pytest.raises(FormatError, match="unknown AMC header") as err:
        read_amc(path, asf)
    assert err.value.line == 3


def _edit_asf(fixtures, tmp_path, old: str, new: str):
    text = _text(fixtures / "60.asf")
    assert old in text
    return _write(tmp_path, "bad.asf", text.replace(old, new, 1))


@pytest.mark.parametrize("old, new, needle, expect", [
    (":bonedata", ":bonedatas", ":bonedatas", "unknown section"),
    ("length 2.29243", "lenght 2.29243", "lenght", "unknown bone keyword 'lenght'"),
    ("angle deg", "angle grad", "angle grad", "'deg' or 'rad'"),
    ("mass 1.0", "weight 1.0", "weight", "unknown units keyword"),
    ("orientation 0 0 0", "orientation 0 0", "orientation 0 0", "expected 3 numbers"),
    ("direction 0.611804 -0.747784 0.257906", "direction 0.611804 x 0.257906",
     "direction 0.611804 x", "expected numbers"),
    ("dof rx ry rz", "dof rx ry rz l", "dof rx ry rz l", "length dof 'l'"),
    ("dof rx ry rz", "dof rx rq rz", "dof rx rq rz", "unknown dof 'rq'"),
    ("dof rx ry rz", "dof tx rx ry rz", "dof tx", "only supported on the root"),
    ("order TX TY TZ RX RY RZ", "order TX TY TZ RX RY RZ RX", "order TX", "repeated"),
    ("axis 0 0 20  XYZ", "axis 0 0 20  XYQ", "XYQ", "rotation order"),
    ("lfemur ltibia", "lfemur lknee", "lfemur lknee", "does not define"),
    ("           (-60.0 70.0)", "", "(-70.0 70.0)", "expected 3 (min max) pairs"),
])
def test_asf_errors(fixtures, tmp_path, old, new, needle, expect):
    path = _edit_asf(fixtures, tmp_path, old, new)
    with pytest.raises(FormatError) as err:
        read_asf(path)
    assert expect in str(err.value) and str(path) in str(err.value)
    if expect.startswith("expected 3 (min max)"):
        assert err.value.line == _line_of(path, "limits (-160.0 20.0)")
    else:
        assert err.value.line == _line_of(path, needle)


def test_missing_files(fixtures, tmp_path, asf):
    with pytest.raises(FormatError, match="cannot read"):
        read_asf(tmp_path / "none.asf")
    with pytest.raises(FormatError, match="cannot read"):
        read_amc(tmp_path / "none.amc", asf)
    with pytest.raises(FormatError, match="needs its skeleton"):
        read_motion(fixtures / "60_01_short.amc")


# -- baking and the CLI ------------------------------------------------------------------------

def test_bake_axes_keeps_forward_kinematics(amc):
    baked = bake_axes(amc)
    assert not baked.skeleton.has_axes and baked.skeleton.names == amc.skeleton.names
    assert {j.rotation_order for j in baked.skeleton.joints} == {"", "ZXY"}
    np.testing.assert_allclose(forward_kinematics(baked), forward_kinematics(amc), atol=1e-10)


def test_cli_convert_amc_to_bvh(fixtures, tmp_path, amc, capsys):
    out = tmp_path / "x.bvh"
    rc = main(["convert", str(fixtures / "60_01_short.amc"), "--asf", str(fixtures / "60.asf"),
               "-o", str(out)])
    assert rc == 0 and out.exists()
    bvh = read_bvh(out)
    assert bvh.frames == amc.frames and bvh.skeleton.names == amc.skeleton.names
    expected = forward_kinematics(amc)
    got = forward_kinematics(bvh)
    assert np.abs(got - expected).max() <= 1e-6 * np.abs(expected).max()


def test_cli_inspect_amc(fixtures, capsys):
    rc = main(["inspect", str(fixtures / "60_01_short.amc"), "--asf", str(fixtures / "60.asf"),
               "--json"])
    assert rc == 0
    info = json.loads(capsys.readouterr().out)
    assert info["format"] == "amc"
    assert (info["joints"], info["end_sites"], info["channels"], info["frames"]) == (31, 7, 62,
                                                                                    240)
    assert info["unit_cm"] == pytest.approx(CMU_UNIT_CM) and info["unit"] == "cmu"


def test_cli_reports_amc_error_in_one_line(fixtures, tmp_path, capsys):
    path = _edit_amc(fixtures, tmp_path, "ltibia 15.2817", "ltibia 15.2817 3")
    rc = main(["inspect", str(path), "--asf", str(fixtures / "60.asf")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and f"{path}:" in err and "ltibia" in err
