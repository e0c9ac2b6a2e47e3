"""Train-step and forward times of the paper6 model at any width, batch and window, float32 and/or bf16.

    python benchmarks/step_times.py HIDDEN BATCH FRAMES [float32,bfloat16]

One JSON line: median seconds of 3 repeats after 2 warm-up calls (`bench.time_train_step` / `bench.time_forward`,
the same timers as `imupose bench`), e.g. `256 16 150` for the 30 Hz recipe at the shipped width (5 s windows)
and `256 16 300` for the 60 Hz one.
"""

import json
import sys

from imupose.apps import bench
from imupose.core import configs

hidden, batch, frames = (int(a) for a in sys.argv[1:4])
precisions = sys.argv[4].split(",") if len(sys.argv) > 4 else ["float32", "bfloat16"]
out = {"hidden": hidden, "B": batch, "T": frames, "machine": bench.machine_info()["cpu"], "loadavg": bench.loadavg()}
for prec in precisions:
    cfg = configs.get_config("paper6", [f"model.hidden={hidden}", f"model.matmul_dtype={prec}"])
    b = bench._batch(cfg, batch, frames)
    out[f"train_{prec}_s"] = round(bench.time_train_step(cfg, b, 3, 2), 4)
    out[f"forward_{prec}_s"] = round(bench.time_forward(cfg, b.x, 3, 2), 4)
print(json.dumps(out))
