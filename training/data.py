"""Training samples on the torch side: a run's (or a folder's) render dataset as a ``torch.utils.data.Dataset``."""

from __future__ import annotations

import numpy as np
import torch

from cordex_warp.render import RenderDataset


class RenderViews(torch.utils.data.Dataset):
    """Per-view tensors of a render dataset (a dataset folder or a run directory):

    ``depth`` (1, H, W) float32 metres (noisy where the dataset has noise; ``depth_clean`` beside it),
    ``rgb`` (3, H, W) float32 in [0, 1], ``mask`` (H, W) int64 (0 background, 1 object, 2 functional,
    3 avoid), ``normal`` (3, H, W) float32 camera frame, ``intrinsics`` (4,) fx, fy, cx, cy,
    ``cam_pose`` (7,) and ``object_pose`` (7,) pos + wxyz in the world frame, ``points`` (P, 3)
    camera-frame samples (NaN where missing), ``object_id`` (str) and ``view`` (int, the view's index
    among its object's views). Shards are read lazily, one at a time per worker."""

    def __init__(self, path: str):
        self.data = RenderDataset(path)

    def __len__(self) -> int:
        return len(self.data)

    def __getitem__(self, i: int) -> dict:
        v = self.data.view(int(i))
        t = lambda a, dt=torch.float32: torch.from_numpy(np.ascontiguousarray(a)).to(dt)  # noqa: E731
        return {"depth": t(v["depth"])[None], "depth_clean": t(v["depth_clean"])[None],
                "rgb": t(v["rgb"]).permute(2, 0, 1) / 255.0, "mask": t(v["mask"], torch.int64),
                "normal": t(v["normal"].astype(np.float32)).permute(2, 0, 1), "intrinsics": t(v["intrinsics"]),
                "cam_pose": t(v["cam_pose"]), "object_pose": t(v["object_pose"]), "points": t(v["points"]),
                "object_id": v["object_id"], "view": int(v["view_index"])}


__all__ = ["RenderViews"]
