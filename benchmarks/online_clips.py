"""Wall time of an online evaluation of the first N test clips (spread over the split) of a bank.

    python benchmarks/online_clips.py BANK [CLIPS] [CHECKPOINT]

Online mode with the streaming stride scheme at the model's rate (window 2.17 s / 0.5 s, stride 1/3 s: 65/15 and
10 frames for a 30 Hz model), MC M=20, bf16, no sigma fit: the per-clip work of `imupose evaluate --mode online`
(`evaluate._pipeline`, which takes the stride). Prints one JSON line: clips, frames, seconds, MPJAE. Run it from
two checkouts (PYTHONPATH) to compare code versions on the same clips.
"""

import json
import sys
import time

import imupose
from imupose.data import pipeline, subsets
from imupose.evaluation import evaluate
from imupose.geometry import rate
from imupose.inference import loading, rates

bank_path = sys.argv[1]
clips = int(sys.argv[2]) if len(sys.argv) > 2 else 30
checkpoint = sys.argv[3] if len(sys.argv) > 3 else "paper6"
model = loading.load_model(checkpoint, precision="bfloat16")
fps = rates.model_fps(model)
window = rate.window_frames(rate.ONLINE_WINDOW_S, fps)
stride = rate.seconds_to_frames(1 / 3, fps)
view = subsets.limit(pipeline.open_bank(bank_path), clips, splits=("test",))
t0 = time.perf_counter()
res = evaluate._pipeline(model, view, "test", mode="online", window=window, mc_samples=20, fit_scale=False,
                         stride=stride)[0]
print(json.dumps({"code": imupose.__file__, "clips": res["sequences"], "frames": res["frames"], "window": window,
                  "stride": stride, "seconds": round(time.perf_counter() - t0, 1), "mpjae_deg": res["mpjae_deg"]}))
