"""Restricted unpickling of numpy-array pickles and torch zip (.pt) files, without importing torch.

`pickle.load` runs whatever callables a file names (`os.system` via `__reduce__`, for instance). The unpicklers
here resolve only an allow-list of globals -- numpy array/dtype/scalar reconstruction, builtin containers and
scalars -- and refuse everything else with `InputError` before anything is called.

Allowed globals are not trusted either: numpy's reconstruction takes dtype flags, shapes and raw bytes from the
file, and an object dtype whose state says otherwise reads file bytes as pointers (a native crash). So every
dtype is rebuilt from its type string alone (byte order is the only state taken from the file) and must be
plain: bool, int, uint, float, complex or a fixed-width string (no object, structured or void dtypes); every
array's shape must match the bytes it comes with; `bytes(n)`/`bytearray(n)` and `numpy.ndarray(...)` cannot
allocate from a count; and the whole file is read first, so no declared length exceeds it.

torch zip files (torch.save since 1.6): a zip with `<prefix>/data.pkl` (the object graph), `<prefix>/data/<key>`
(raw little-endian storage bytes) and optionally `<prefix>/byteorder`. Tensors appear in data.pkl as
`torch._utils._rebuild_tensor_v2(persistent_id('storage', torch.<Type>Storage, key, location, numel),
offset, size, stride, requires_grad, backward_hooks)`; here the storage becomes a numpy array read from the zip
entry and the rebuild makes a strided numpy view, copied into a contiguous array.
"""

from __future__ import annotations

import builtins
import collections
import functools
import io
import pickle
import struct
import types
import zipfile
import zlib

import numpy as np

from imupose.core import limits
from imupose.core.errors import InputError

# Found from numpy itself so the names match both numpy 1 (numpy.core) and numpy 2 (numpy._core) pickles.
_np_reconstruct = np.ndarray.__reduce__(np.zeros(1))[0]
_np_scalar = np.float64(0).__reduce__()[0]
_np_frombuffer = np.zeros(2).__reduce_ex__(5)[0]
PICKLE_FACTOR = 3  # peak memory of unpickling, in multiples of the pickle's size
_PLAIN_KINDS = "biufcSU"  # no pointers inside: bool, int, uint, float, complex, fixed-width bytes/str


class _Refused(pickle.UnpicklingError):
    pass


def _plain(dtype) -> np.dtype:
    if not isinstance(dtype, np.dtype):
        raise _Refused(f"expected a numpy dtype, got {type(dtype).__name__}")
    if dtype.hasobject or dtype.fields is not None or dtype.subdtype is not None or dtype.kind not in _PLAIN_KINDS:
        raise _Refused(f"refusing dtype {dtype}: only plain numeric or string arrays")
    return dtype


def _dtype(spec, align=False, copy=False):
    """`numpy.dtype` from a type string only ('f8', 'i4', 'U2', ...); its state is applied in `_build`."""
    if not isinstance(spec, str) or len(spec) > 8:
        raise _Refused(f"refusing dtype spec {type(spec).__name__}")
    try:
        return _plain(np.dtype(spec))
    except TypeError as e:
        raise _Refused(f"bad dtype {spec!r} ({e})") from None


def _count(shape) -> int:
    if isinstance(shape, int):
        shape = (shape,)
    if not isinstance(shape, tuple) or len(shape) > 32 or not all(isinstance(s, int) and s >= 0 for s in shape):
        raise _Refused("bad array shape")
    n = 1
    for s in shape:
        n *= s
    return n


class _NDArrayClass:
    """Stands in for `numpy.ndarray` as `_reconstruct`'s first argument; calling it directly is refused."""

    def __call__(self, *args, **kwargs):
        raise _Refused("refusing numpy.ndarray(...) from a pickle (only as _reconstruct's class)")


_NDARRAY = _NDArrayClass()


def _reconstruct(cls, shape, dtype):
    if cls is not _NDARRAY:
        raise _Refused("_reconstruct of a class other than numpy.ndarray")
    if isinstance(dtype, bytes):
        dtype = dtype.decode("latin1")
    dtype = _dtype(dtype) if isinstance(dtype, str) else _plain(dtype)
    if _count(shape) * dtype.itemsize > (1 << 20):
        raise _Refused("_reconstruct of a large placeholder array")
    return _np_reconstruct(np.ndarray, shape, dtype)


def _scalar(dtype, data=None):
    dtype = _plain(dtype)
    if not isinstance(data, bytes) or len(data) != dtype.itemsize:
        raise _Refused(f"numpy scalar of dtype {dtype} needs {dtype.itemsize} bytes")
    return _np_scalar(dtype, data)


def _frombuffer(buf, dtype, shape, order="C"):
    dtype = _plain(dtype)
    if not isinstance(buf, (bytes, bytearray, memoryview)) or _count(shape) * dtype.itemsize != len(buf):
        raise _Refused("numpy buffer does not match its shape and dtype")
    return _np_frombuffer(buf, dtype, shape, order)


def _no_count(typ):
    def make(*args):
        if args and isinstance(args[0], int):
            raise _Refused(f"refusing {typ.__name__}(int) from a pickle")
        return typ(*args)

    return make


def _build_ndarray(arr: np.ndarray, state) -> None:
    if not (isinstance(state, tuple) and len(state) == 5):
        raise _Refused("bad ndarray state")
    _version, shape, dtype, fortran, data = state
    dtype = _plain(dtype)
    n = _count(shape)
    if isinstance(data, str):  # Python-2 pickles: the raw bytes as a latin-1 str
        data = data.encode("latin1")
    if not isinstance(data, (bytes, bytearray)) or len(data) != n * dtype.itemsize:
        raise _Refused(f"array of shape {shape} and dtype {dtype} does not match its {len(data)} data bytes"
                       if isinstance(data, (bytes, bytearray)) else "array data is not raw bytes")
    arr.__setstate__((_version, shape, dtype, bool(fortran), bytes(data)))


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
    ("numpy", "ndarray"): _NDARRAY,
    ("numpy", "dtype"): _dtype,
    ("_codecs", "encode"): _codecs_encode,
}
_BUILTINS = ("dict", "list", "tuple", "set", "frozenset", "int", "float", "complex", "str", "bool", "slice")
for _m in ("builtins", "__builtin__"):
    _NUMPY_GLOBALS.update({(_m, n): getattr(builtins, n) for n in _BUILTINS})
    _NUMPY_GLOBALS.update({(_m, t.__name__): _no_count(t) for t in (bytes, bytearray)})
_NUMPY_GLOBALS[("collections", "OrderedDict")] = collections.OrderedDict


class RestrictedUnpickler(pickle._Unpickler):
    """Unpickler that resolves only numpy array reconstruction and builtin containers/scalars.

    The pure-Python unpickler, so that BUILD (`__setstate__` with state from the file) can be checked: numpy
    dtypes take only their byte order from it, arrays only a shape and dtype that match their bytes.

    Raises:
      pickle.UnpicklingError: for any other global (caught and turned into `InputError` by the loaders).
    """

    allowed = types.MappingProxyType(_NUMPY_GLOBALS)  # read-only: the allow-list is not extensible at runtime
    dispatch = dict(pickle._Unpickler.dispatch)

    def find_class(self, module, name):
        try:
            return self.allowed[(str(module), str(name))]
        except KeyError:
            raise pickle.UnpicklingError(f"refusing to load global {str(module)[:60]}.{str(name)[:60]}: only "
                                         f"numpy arrays and builtin containers are allowed") from None

    def persistent_load(self, pid):
        raise pickle.UnpicklingError("persistent ids are not allowed in this file")

    def _build(self):
        stack = self.stack
        state = stack.pop()
        inst = stack[-1]
        if isinstance(inst, np.dtype):
            order = state[1] if isinstance(state, tuple) and len(state) > 1 else "|"
            if order not in ("<", ">", "=", "|"):
                raise _Refused("bad dtype byte order")
            stack[-1] = inst.newbyteorder(order) if order in "<>" and inst.itemsize > 1 else inst
        elif isinstance(inst, np.ndarray):
            _build_ndarray(inst, state)
        elif isinstance(inst, (dict, list, set, collections.OrderedDict)) and not state:
            pass
        else:
            raise _Refused(f"refusing to set the state of a {type(inst).__name__}")

    dispatch[pickle.BUILD[0]] = _build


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
        data = fileobj.read()
        # the file's bytes, the unpickler's copies of its byte strings, and the arrays built from them
        limits.check_bytes(PICKLE_FACTOR * len(data), where, f"unpickling {len(data)} bytes")
        return RestrictedUnpickler(io.BytesIO(data), encoding=encoding).load()
    except pickle.UnpicklingError as e:
        raise InputError(f"{where}: unsafe or invalid pickle ({str(e)[:300]})") from None
    except RecursionError:
        raise InputError(f"{where}: corrupt pickle (nested too deeply)") from None
    except (EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError, MemoryError,
            OverflowError, UnicodeDecodeError, ImportError, struct.error) as e:
        if isinstance(e, InputError):
            raise
        raise InputError(f"{where}: corrupt pickle ({type(e).__name__}: {str(e)[:200]})") from None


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
                       metadata=None, *, budget=None):
    """A contiguous copy of the strided view; `budget(nbytes, what)` is called before it is allocated (the
    unpickler's running total for the whole file, so that a stride-0 tensor of a few bytes of storage, or many
    tensors, are counted as what they materialise)."""
    if not isinstance(storage, np.ndarray):
        raise pickle.UnpicklingError("tensor storage is not an array")
    size, stride = tuple(int(s) for s in size), tuple(int(s) for s in stride)
    if len(size) != len(stride) or any(s < 0 for s in size) or any(s < 0 for s in stride):
        raise pickle.UnpicklingError(f"bad tensor size/stride {size}/{stride}")
    offset = int(storage_offset)
    if any(s == 0 for s in size):
        return np.zeros(size, storage.dtype)
    nbytes = float(np.prod([float(s) for s in size])) * storage.dtype.itemsize
    if budget is not None:
        budget(nbytes, f"a tensor of size {size}")
    elif nbytes > limits.memory_budget():
        raise pickle.UnpicklingError(f"tensor of size {size} is over the memory budget (IMUPOSE_MEMORY_BUDGET)")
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

    def __init__(self, file, zf: zipfile.ZipFile, prefix: str, byteorder: str, where: str, already: float = 0.0):
        super().__init__(file, encoding="utf-8")
        self._zf, self._prefix, self._order = zf, prefix, "<" if byteorder == "little" else ">"
        self._cache: dict[str, np.ndarray] = {}
        self._where = where
        self._total = float(already)  # bytes this file has made us allocate so far (data.pkl, storages, tensors)

    def _budget(self, nbytes: float, what: str) -> None:
        """Adds `nbytes` (about to be allocated for `what`) to the file's total; over the memory budget it is an
        `InputError` naming the file, before the allocation."""
        limits.check_bytes(self._total + nbytes, self._where,
                           f"{what} (with the {self._total:.0f} bytes of this file's other tensors and storages)"
                           if self._total else what)
        self._total += nbytes

    def find_class(self, module, name):
        if (str(module), str(name)) == ("torch._utils", "_rebuild_tensor_v2"):
            return functools.partial(_rebuild_tensor_v2, budget=self._budget)
        return super().find_class(module, name)

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"
                and isinstance(pid[1], _StorageType) and isinstance(pid[2], (str, int))
                and isinstance(pid[4], int) and pid[4] >= 0):
            raise pickle.UnpicklingError(f"unsupported persistent id (a {type(pid).__name__})")
        _, stype, key, _location, numel = pid
        key = str(key)
        if key not in self._cache:
            name = f"{self._prefix}data/{key}"
            try:
                size = self._zf.getinfo(name).file_size
            except KeyError:
                raise pickle.UnpicklingError(f"missing storage entry {name}") from None
            dtype = stype.dtype.newbyteorder(self._order) if stype.dtype.itemsize > 1 else stype.dtype
            if size < int(numel) * dtype.itemsize:
                raise pickle.UnpicklingError(f"storage {name} is truncated")
            # the entry's bytes while they are read, then the native-order copy kept
            self._budget(size + int(numel) * dtype.itemsize, f"tensor storage {name}")
            raw = self._zf.read(name)
            if len(raw) < int(numel) * dtype.itemsize:
                raise pickle.UnpicklingError(f"storage {name} is truncated")
            self._cache[key] = np.frombuffer(raw, dtype, count=int(numel)).astype(stype.dtype.newbyteorder("="))
            del raw
            self._total -= size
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
        encrypted = [zi.filename for zi in zf.infolist() if zi.flag_bits & 0x1]
        if encrypted:
            raise InputError(f"{where}: encrypted torch file (zip entry {encrypted[0][:100]!r} is encrypted; "
                             f"imupose reads only unencrypted files: save it again without encryption)")
        pkls = [n for n in zf.namelist() if n.endswith("data.pkl") and n.count("/") == 1]
        if not pkls:
            raise InputError(f"{where}: torch zip without a <name>/data.pkl entry")
        prefix = pkls[0][: -len("data.pkl")]
        try:
            order = "little"
            if prefix + "byteorder" in zf.namelist():
                if zf.getinfo(prefix + "byteorder").file_size > 16:
                    raise InputError(f"{where}: corrupt torch file (byteorder entry too large)")
                order = zf.read(prefix + "byteorder").decode().strip()
            pkl_size = zf.getinfo(pkls[0]).file_size
            limits.check_bytes(pkl_size, where, "the torch file's data.pkl")
            data = zf.read(pkls[0])
            return _TorchUnpickler(io.BytesIO(data), zf, prefix, order, where, already=pkl_size).load()
        except InputError:
            raise
        except pickle.UnpicklingError as e:
            raise InputError(f"{where}: unsafe or invalid torch file ({str(e)[:300]})") from None
        except RecursionError:
            raise InputError(f"{where}: corrupt torch file (nested too deeply)") from None
        except (EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError, MemoryError,
                OverflowError, UnicodeDecodeError, zipfile.BadZipFile, ImportError, NotImplementedError, OSError,
                zlib.error) as e:
            raise InputError(f"{where}: corrupt torch file ({type(e).__name__}: {e})") from None
