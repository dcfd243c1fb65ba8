"""``tvfdit eval --camera``: a policy whose cameras have other names renders the scene cameras named."""

import numpy as np
import pytest

from tvfdit.cli.eval import scene_cameras, with_scene_cameras
from tvfdit.config import ConfigError
from tvfdit.runtime.spec import PolicySpec

SPEC = PolicySpec(cameras=("front", "left_wrist"), n_frames=1, image_size=(8, 8))


def test_camera_maps_policy_names_to_scene_cameras_or_recorded_keys():
    assert scene_cameras(SPEC, ["front=top"]) == {"front": "top", "left_wrist": "left_wrist"}
    # the key `tvfdit sim record` stores the top camera under names the same scene camera
    assert scene_cameras(SPEC, ["front=cam_high"]) == {"front": "top", "left_wrist": "left_wrist"}
    assert scene_cameras(SPEC, ["front=observation.images.cam_high", "left_wrist=cam_right_wrist"]) == {
        "front": "top", "left_wrist": "right_wrist"
    }  # fmt: skip


@pytest.mark.parametrize(
    ("items", "message"),
    [
        (["back=top"], r"the policy has no camera 'back'; its cameras are \['front', 'left_wrist'\]"),
        (["front=left_wrist"], "two policy cameras would render the same scene camera"),
        (["front"], "write NAME=DATASET_KEY"),
    ],
)
def test_camera_mistakes_name_the_fix(items, message):
    with pytest.raises(ConfigError, match=message):
        scene_cameras(SPEC, items)


def test_the_policy_gets_its_own_camera_names_from_the_renamed_scene():
    seen = []

    def infer(model_input):
        seen.append(sorted(model_input["images"]))
        return np.zeros((1, 4, 14), np.float32)

    renamed, spec = with_scene_cameras(infer, SPEC, {"front": "top", "left_wrist": "left_wrist"})
    assert spec.cameras == ("top", "left_wrist")  # what the simulation renders
    renamed({"images": {"top": 1, "left_wrist": 2}, "prompt": "p"})
    assert seen == [["front", "left_wrist"]]
    same, spec2 = with_scene_cameras(infer, SPEC, {"front": "front", "left_wrist": "left_wrist"})
    assert same is infer and spec2 is SPEC
