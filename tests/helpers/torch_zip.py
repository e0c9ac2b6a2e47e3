"""torch.save-style files written by hand, for the readers that accept them without PyTorch."""

import struct
import zipfile

import numpy as np


def write_torch_zip(path, arr: np.ndarray, storage="FloatStorage", extra_global=None, stride=None):
    """A torch.save-style zip of one tensor, written by hand (protocol 2, like torch)."""
    arr = np.ascontiguousarray(arr)
    shape = arr.shape
    stride = stride or tuple(int(s // arr.itemsize) for s in arr.strides)

    def tup(vals):
        return b"(" + b"".join(b"J" + struct.pack("<i", v) for v in vals) + b"t"

    glob = extra_global or b"torch._utils\n_rebuild_tensor_v2\n"
    pkl = (b"\x80\x02c" + glob + b"((X\x07\x00\x00\x00storagec" + f"torch\n{storage}\n".encode()
           + b"X\x01\x00\x00\x000X\x03\x00\x00\x00cpuJ" + struct.pack("<i", arr.size) + b"tQK\x00"
           + tup(shape) + tup(stride) + b"\x89ccollections\nOrderedDict\n)RtR.")
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("archive/data.pkl", pkl)
        z.writestr("archive/data/0", arr.tobytes())
        z.writestr("archive/version", "3\n")
