"""Scene families of the scanner simulator (issue 17): valid scenes and poses, the tuned-on / held-out split,
double reflections, glass that does not occlude, and bad family names."""

import numpy as np
import pytest

from fgslam.cli import main
from fgslam.errors import InputError
from fgslam.io.hallwaylog import HallwayScene, ScannerMeta
from frontends.scanners.families import FAMILIES, Role, family, family_scene
from frontends.scanners.scene import MATERIALS, distance_to_segments
from frontends.sim.hallway import HallwaySimConfig, simulate_scene_log


@pytest.mark.parametrize("fam", FAMILIES, ids=[f.name for f in FAMILIES])
def test_family_scene_and_poses_are_valid_and_seeded(fam):
    scene, poses = family_scene(fam.name, fam.seeds[0])
    assert len(poses) >= 3 and np.all(np.isfinite(poses))
    assert np.min(distance_to_segments(poses[:, :2], scene.segments_xy)) > 0.5  # no pose inside a wall
    assert set(scene.segment_materials) <= set(scene.materials)
    if fam.role is Role.HELD_OUT:
        other, _ = family_scene(fam.name, fam.seeds[1])
        assert not np.array_equal(other.segments_xy, scene.segments_xy)  # the seed changes the scene


def test_tuned_and_held_out_families_are_disjoint_and_both_cover_hallways_and_rooms():
    tuned = {f.name for f in FAMILIES if f.role is Role.TUNED}
    held = {f.name for f in FAMILIES if f.role is Role.HELD_OUT}
    assert tuned and held and not tuned & held
    for kind in ("hallway", "room"):
        assert any(f.kind == kind for f in FAMILIES if f.role is Role.HELD_OUT)
    with pytest.raises(InputError, match="unknown scene family"):
        family("cave")


def _one_target_log(wall_material, multipath, seed=3):
    """A point target 2 m in front of the pose with a wall at y = -1 (and, for the occlusion case, between)."""
    mats = {"plaster": dict(MATERIALS["plaster"]), "glass": {"reflectivity_db": -6.0, "exponent": 30.0,
                                                              "swerling": "swerling1", "occludes": False}}
    seg = np.array([[-3.0, -1.0, 5.0, -1.0], [1.0, -0.8, 1.0, 0.8]])
    scene = HallwayScene("t", seg, ("floor_wall", "screen"), ("plaster", wall_material),
                         np.array([[2.0, 0.0, 0.0]]), ("target",), np.array([5.0]), ("swerling0",), mats)
    cfg = HallwaySimConfig(scene="office", seed=seed, scanner=ScannerMeta(scans_per_pose=1), multipath=multipath)
    return simulate_scene_log(scene, np.zeros((1, 3)), cfg)


def test_glass_lets_the_radar_through_and_plaster_does_not():
    seen = {m: int(np.sum(_one_target_log(m, False).labels == "target")) for m in ("glass", "plaster")}
    assert seen["glass"] > 50 and seen["plaster"] == 0


def test_double_reflections_appear_at_the_image_range_only_with_multipath():
    on, off = _one_target_log("glass", True), _one_target_log("glass", False)
    assert "multipath" not in set(off.labels)
    mp = on.labels == "multipath"
    assert mp.sum() > 10
    # the image of the target across y = -1 lies at (2, -2): range sqrt(8) from the pose (sensors within 0.4 m)
    r = on.columns["range"][mp & (on.columns["rig"] == 1)]
    assert np.any(np.abs(r - np.sqrt(8.0)) < 0.15)


def test_cli_family_option_and_bad_name(tmp_path, capsys):
    assert main(["simulate", "hallway", str(tmp_path / "log"), "--family", "cave", "--quiet"]) == 1
    err = capsys.readouterr().err.strip()
    assert "unknown scene family" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "log").exists()
