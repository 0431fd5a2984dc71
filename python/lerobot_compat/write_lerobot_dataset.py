"""Writes a small v3.0 dataset with stock LeRobot (argv: root, video|image), for dualcot to read."""
import sys, numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset
root = sys.argv[1]; use_video = sys.argv[2] == "video"
features = {
    "observation.images.image": {"dtype": "video" if use_video else "image", "shape": (64, 64, 3), "names": ["height", "width", "channels"]},
    "observation.state": {"dtype": "float32", "shape": (8,), "names": None},
    "action": {"dtype": "float32", "shape": (7,), "names": None},
}
ds = LeRobotDataset.create("local/lerobot-made", fps=10, root=root, features=features, use_videos=use_video)
rng = np.random.default_rng(0)
for e in range(2):
    for t in range(15):
        img = np.zeros((64, 64, 3), np.uint8); img[:, :, 0] = t * 10; img[10:20, (t*3)%50:(t*3)%50+10, 1] = 200
        ds.add_frame({"observation.images.image": img, "observation.state": np.full(8, e + t * 0.1, np.float32),
                      "action": np.full(7, t * 0.01 - e, np.float32), "task": f"task number {e}"})
    ds.save_episode()
ds.finalize()
print("written", ds.meta.total_episodes, ds.meta.total_frames)
