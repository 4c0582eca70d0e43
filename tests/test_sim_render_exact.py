"""The sim renderer's images, pinned bit for bit by checksums.

The checksums are of frames rendered by the compiled renderer (drivers/sim/_render_kernels.py,
the render as of the commit that added it), for every scenario incl. motion blur, JPEG
and strong lens distortion: frames (0, 1, 57, 150, 299) of a 3 s scene, then
`render_at(1.2345)` (noise keyed by the time) and `render_at(0.77, noise_key=12345)`.
They are the same values as the cv2.remap renderer's (commit 54e1e26, on whose images
tests/test_accuracy.py was tuned, and its cheaper successors up to 67cb1f5): in this
environment (numpy 2.4, numba 0.68, OpenCV 5.1) the kernels reproduce cv2.remap's
arithmetic exactly. After an upgrade that changes them, first check that
tests/test_sim_render_kernels.py (the kernels against the cv2.remap renderer, which it
keeps as the reference: at most one grey level apart) still passes, then regenerate the
checksums from the current drivers/sim/scene.py.
"""

from __future__ import annotations

import hashlib
import time

import numpy as np
import pytest

from drivers.camera.sim import _RENDER_AHEAD, SimCamera
from drivers.sim.scenarios import SCENARIOS, get_scenario
from drivers.sim.scene import Scene
from drivers.sim.world import World

FRAMES = (0, 1, 57, 150, 299)

REFERENCE: dict[str, tuple[str, ...]] = {
    "constant": (
        "48f8e05abad70d5c",
        "6ed3757d37719cd2",
        "d78be61938cfe239",
        "bf20a9c989c87ec7",
        "01eb4cad1b07371b",
        "8bed70a55b3c60d7",
        "b9c76fb8cb4a1da4",
    ),
    "braking-ramp": (
        "63e6ac3a6fad718e",
        "a6804a1ae3a50eb4",
        "7102b8ae1c0e2868",
        "0cb5be07d97ddf79",
        "1e6fac1ad7f594a1",
        "ba4dd022680eb2ce",
        "685661d9652087ec",
    ),
    "lockup": (
        "0847bdaa9d68a41c",
        "9cad3a0529c23200",
        "ec8b36e3adcdf145",
        "8142c5b688f861d7",
        "a39e7bc89cd3c883",
        "ca12ab43070fd3f5",
        "397c7a9c6502f8bc",
    ),
    "slow-drive": (
        "8e7913c2a56bc2ff",
        "fb2bac3e94df0e1d",
        "ed9f9ee704377fa7",
        "051af367c6b53480",
        "e6b817f480237827",
        "fdf3b1eb28147cdd",
        "b508224ca260a748",
    ),
    "fast-blur": (
        "8ed0740226b27d0f",
        "dfcf39895c71a108",
        "5efae3d542a71a7e",
        "3d334cffb01e4bba",
        "ed6ab1ac4df9e160",
        "75f8a3e3cdd68920",
        "34bd227d0d21983d",
    ),
    "distorted": (
        "0fcf91ed51f6a197",
        "8c24ecbac9e6595d",
        "0a5af107fe54f295",
        "5d67cf71518903e5",
        "34f601cb8307086c",
        "97a805d5ef4b181b",
        "c678e3f517e5eeec",
    ),
    "sine-slip": (
        "912b4b6b773be33c",
        "6cb203e77d57e6b0",
        "bcf53eddab10ee3c",
        "aae4611ba9690ed4",
        "ea811e68d8220b9d",
        "4d2aa000a809590b",
        "9155fd40c4b16bd8",
    ),
    "random": (
        "af71119681246bd8",
        "da8ce88d6f841bbe",
        "c2e10cafff1382e6",
        "4af92565c87c2114",
        "1a0cf9463b0299c5",
        "33dd6f84e5d8b1a7",
        "c81b9e87d7442cd4",
    ),
}


def _digest(image: np.ndarray) -> str:
    return hashlib.sha256(image.tobytes()).hexdigest()[:16]


def test_every_scenario_has_a_reference() -> None:
    assert set(REFERENCE) == set(SCENARIOS)


@pytest.mark.parametrize("name", sorted(REFERENCE))
def test_images_identical_to_the_pinned_checksums(name: str) -> None:
    scene = Scene(get_scenario(name, duration_s=3.0))
    got = [_digest(scene.render(i)) for i in FRAMES]
    got.append(_digest(scene.render_at(1.2345)))
    got.append(_digest(scene.render_at(0.77, noise_key=12345)))
    assert tuple(got) == REFERENCE[name]


def test_render_into_a_buffer_and_buffers_not_shared() -> None:
    scene = Scene(get_scenario("fast-blur", duration_s=1.0))  # blur + JPEG paths
    first = scene.render(3)
    second = scene.render(4)
    assert not np.array_equal(first, second)
    assert _digest(first) == _digest(scene.render(3))  # the second render did not touch it
    out = np.full((480, 640), 7, np.uint8)
    assert scene.render_at(scene.time_s(3), noise_key=3, out=out) is out
    assert np.array_equal(out, first)
    with pytest.raises(ValueError, match="out must be"):
        scene.render_at(0.0, out=np.zeros((480, 641), np.uint8))


def test_world_gives_the_scene_truth_without_building_pictures() -> None:
    config = get_scenario("braking-ramp", duration_s=2.0, jitter_s=0.001)
    world = World(config)
    scene = Scene(config)
    for i in (0, 17, 150):
        assert world.time_s(i) == scene.time_s(i)
        assert world.truth(i) == scene.truth(i)
    shared = Scene(config, world=world)
    assert shared.truth_at(0.5, frame=3) == world.truth_at(0.5, frame=3)
    assert not scene._built and not shared._built  # truth alone built no textures/maps
    with pytest.raises(ValueError, match="another configuration"):
        Scene(get_scenario("lockup"), world=world)


def test_render_process_camera_builds_no_pictures_and_keeps_truth() -> None:
    cam = SimCamera(scenario="braking-ramp", duration_s=2.0, jitter_s=0.0005)
    ref = Scene(get_scenario("braking-ramp", duration_s=2.0, jitter_s=0.0005))
    with cam:
        frame = cam.read_frame(5.0)
        assert cam.truth_for(frame.seq).slip == cam.scene.truth_at(
            cam.trigger_time_s(frame.seq)).slip
        assert cam.world.time_s(9) == ref.time_s(9)
        assert not cam.scene._built  # rendering happens in the child only
        assert np.array_equal(frame.image, ref.render_at(cam.trigger_time_s(frame.seq),
                                                         noise_key=frame.seq))


def test_a_reader_that_is_behind_wastes_no_renders() -> None:
    # 60 ms between reads: each time the reader comes back the 4-frame device buffer has
    # overrun (40 ms), so it skips frames; once it is seen behind, none of them may have
    # been rendered. (The first read came in time: the frames after it were rendered ahead
    # and then skipped; that one transition may cost as many renders as are made ahead.)
    cam = SimCamera(scenario="constant", width=320, height=240)
    with cam:
        seqs = []
        for i in range(10):
            seqs.append(cam.read_frame(2.0).seq)
            if i == 1:
                unused_after_start = cam.counters().get("render_unused", 0)
            time.sleep(0.06)
        c = cam.counters()
    assert c.get("overruns", 0) > 0 and seqs[-1] - seqs[0] > len(seqs)
    assert unused_after_start <= _RENDER_AHEAD
    assert c.get("render_unused", 0) == unused_after_start
