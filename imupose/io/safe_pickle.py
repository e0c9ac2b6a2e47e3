"""Restricted unpickling of numpy-array pickles and torch zip (.pt) files, without importing torch.

`pickle.load` runs whatever callables a file names (`os.system` via `__reduce__`, for instance). The unpicklers
here resolve only an allow-list of globals -- numpy array/dtype/scalar reconstruction, builtin containers and
scalars -- and refuse everything else with `InputError` before anything is called.

torch zip files (torch.save since 1.6): a zip with `<prefix>/data.pkl` (the object graph), `<prefix>/data/<key>`
(raw little-endian storage bytes) and optionally `<prefix>/byteorder`. Tensors appear in data.pkl as
`torch._utils._rebuild_tensor_v2(persistent_id('storage', torch.<Type>Storage, key, location, numel),
offset, size, stride, requires_grad, backward_hooks)`; here the storage becomes a numpy array read from the zip
entry and the rebuild makes a strided numpy view, copied into a contiguous array.
"""

from __future__ import annotations

import builtins
import collections
import io
import pickle
import types
import zipfile
import zlib

import numpy as np

from imupose.core.errors import InputError

# Found from numpy itself so the names match both numpy 1 (numpy.core) and numpy 2 (numpy._core) pickles.
_reconstruct = np.ndarray.__reduce__(np.zeros(1))[0]
_scalar = np.float64(0).__reduce__()[0]
_frombuffer = np.zeros(2).__reduce_ex__(5)[0]


def _codecs_encode(obj, encoding="utf-8", errors="strict"):
    # Protocol-2 pickles of bytes from Python 3 go through _codecs.encode(text, 'latin1'); allow only that.
    if not isinstance(obj, str) or str(encoding).lower().replace("-", "").replace("_", "") not in (
            "latin1", "iso88591", "utf8", "ascii"):
        raise pickle.UnpicklingError("_codecs.encode only allowed for text with a latin-1/utf-8 codec")
    return obj.encode(encoding, errors)


_NUMPY_GLOBALS = {
    **{(m, "_reconstruct"): _reconstruct for m in ("numpy.core.multiarray", "numpy._core.multiarray")},
    **{(m, "scalar"): _scalar for m in ("numpy.core.multiarray", "numpy._core.multiarray")},
    **{(m, "_frombuffer"): _frombuffer for m in ("numpy.core.numeric", "numpy._core.numeric")},
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
    ("_codecs", "encode"): _codecs_encode,
}
_BUILTINS = ("dict", "list", "tuple", "set", "frozenset", "int", "float", "complex", "str", "bytes",
             "bytearray", "bool", "slice", "range")
for _m in ("builtins", "__builtin__"):
    _NUMPY_GLOBALS.update({(_m, n): getattr(builtins, n) for n in _BUILTINS})
_NUMPY_GLOBALS[("collections", "OrderedDict")] = collections.OrderedDict
# numpy dtype classes (numpy >= 1.25 pickles dtypes as numpy.dtypes.Float32DType etc.).
for _name in dir(getattr(np, "dtypes", None) or ()):
    if _name.endswith("DType"):
        _NUMPY_GLOBALS[("numpy.dtypes", _name)] = getattr(np.dtypes, _name)


class RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that resolves only numpy array reconstruction and builtin containers/scalars.

    Raises:
      pickle.UnpicklingError: for any other global (caught and turned into `InputError` by the loaders).
    """

    allowed = types.MappingProxyType(_NUMPY_GLOBALS)  # read-only: the allow-list is not extensible at runtime

    def find_class(self, module, name):
        try:
            return self.allowed[(module, name)]
        except KeyError:
            raise pickle.UnpicklingError(f"refusing to load global {module}.{name}: only numpy arrays and "
                                         f"builtin containers are allowed") from None

    def persistent_load(self, pid):
        raise pickle.UnpicklingError("persistent ids are not allowed in this file")


def load(fileobj, *, where: str = "pickle", encoding: str = "latin1"):
    """Restricted `pickle.load` (numpy arrays, dicts, lists, tuples, scalars only).

    Args:
      fileobj: binary file object.
      where: the file name for error messages.
      encoding: how Python-2 str objects are decoded; "latin1" is what numpy arrays pickled under Python 2
        (DIP-IMU, TotalCapture) need.

    Raises:
      InputError: a disallowed global, a corrupt or truncated pickle.
    """
    try:
        return RestrictedUnpickler(fileobj, encoding=encoding).load()
    except pickle.UnpicklingError as e:
        raise InputError(f"{where}: unsafe or invalid pickle ({e})") from None
    except (EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError, MemoryError,
            OverflowError, UnicodeDecodeError, ImportError) as e:
        raise InputError(f"{where}: corrupt pickle ({type(e).__name__}: {e})") from None


def load_path(path, **kwargs):
    """`load` from a file path."""
    with open(path, "rb") as f:
        return load(f, where=str(path), **kwargs)


# ---------------------------------------------------------------------------------------------- torch zip

_TORCH_DTYPES = {
    "DoubleStorage": np.float64, "FloatStorage": np.float32, "HalfStorage": np.float16,
    "LongStorage": np.int64, "IntStorage": np.int32, "ShortStorage": np.int16, "CharStorage": np.int8,
    "ByteStorage": np.uint8, "BoolStorage": np.bool_,
}


class _StorageType:
    def __init__(self, dtype):
        self.dtype = np.dtype(dtype)


def _rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad=False, backward_hooks=None,
                       metadata=None):
    if not isinstance(storage, np.ndarray):
        raise pickle.UnpicklingError("tensor storage is not an array")
    size, stride = tuple(int(s) for s in size), tuple(int(s) for s in stride)
    if len(size) != len(stride) or any(s < 0 for s in size) or any(s < 0 for s in stride):
        raise pickle.UnpicklingError(f"bad tensor size/stride {size}/{stride}")
    offset = int(storage_offset)
    if any(s == 0 for s in size):
        return np.zeros(size, storage.dtype)
    last = offset + sum((n - 1) * s for n, s in zip(size, stride))
    if offset < 0 or last >= storage.size:
        raise pickle.UnpicklingError(f"tensor of size {size} does not fit its storage of {storage.size} elements")
    item = storage.dtype.itemsize
    view = np.lib.stride_tricks.as_strided(storage[offset:], shape=size, strides=[s * item for s in stride],
                                           writeable=False)
    return np.array(view)


class _TorchUnpickler(RestrictedUnpickler):
    allowed = types.MappingProxyType({
        **_NUMPY_GLOBALS,
        ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor_v2,
        **{("torch", n): _StorageType(d) for n, d in _TORCH_DTYPES.items()},
    })

    def __init__(self, file, zf: zipfile.ZipFile, prefix: str, byteorder: str):
        super().__init__(file, encoding="utf-8")
        self._zf, self._prefix, self._order = zf, prefix, "<" if byteorder == "little" else ">"
        self._cache: dict[str, np.ndarray] = {}

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"
                and isinstance(pid[1], _StorageType)):
            raise pickle.UnpicklingError(f"unsupported persistent id {pid!r:.80}")
        _, stype, key, _location, numel = pid
        key = str(key)
        if key not in self._cache:
            name = f"{self._prefix}data/{key}"
            try:
                raw = self._zf.read(name)
            except KeyError:
                raise pickle.UnpicklingError(f"missing storage entry {name}") from None
            dtype = stype.dtype.newbyteorder(self._order) if stype.dtype.itemsize > 1 else stype.dtype
            if len(raw) < int(numel) * dtype.itemsize:
                raise pickle.UnpicklingError(f"storage {name} is truncated")
            self._cache[key] = np.frombuffer(raw, dtype, count=int(numel)).astype(stype.dtype.newbyteorder("="))
        return self._cache[key]


def load_torch_zip(path):
    """Reads a torch.save zip file (tensors become numpy arrays) without importing torch.

    Returns:
      The saved object with every tensor replaced by a numpy array (dicts/lists/tuples kept).

    Raises:
      InputError: not a zip (e.g. a legacy pre-1.6 torch file), no data.pkl, a disallowed global, or a
        truncated/corrupt entry.
    """
    where = str(path)
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, NotImplementedError, OSError, EOFError) as e:
        if isinstance(e, (FileNotFoundError, PermissionError, IsADirectoryError)):
            raise
        raise InputError(f"{where}: not a torch zip file ({e}; legacy pre-1.6 torch files are not supported: "
                         f"re-save with torch >= 1.6 or convert to .npz)") from None
    with zf:
        pkls = [n for n in zf.namelist() if n.endswith("data.pkl") and n.count("/") == 1]
        if not pkls:
            raise InputError(f"{where}: torch zip without a <name>/data.pkl entry")
        prefix = pkls[0][: -len("data.pkl")]
        try:
            order = zf.read(prefix + "byteorder").decode().strip() if prefix + "byteorder" in zf.namelist() \
                else "little"
            data = zf.read(pkls[0])
            return _TorchUnpickler(io.BytesIO(data), zf, prefix, order).load()
        except pickle.UnpicklingError as e:
            raise InputError(f"{where}: unsafe or invalid torch file ({e})") from None
        except (EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError, MemoryError,
                OverflowError, UnicodeDecodeError, zipfile.BadZipFile, ImportError, NotImplementedError, OSError,
                zlib.error) as e:
            raise InputError(f"{where}: corrupt torch file ({type(e).__name__}: {e})") from None
