"""The cascade's inference kernel in C (``native_kernel.c``), built once per machine and loaded through ctypes.

Where a C compiler exists this is the fast path of :meth:`CascadeModel.predict` and ``predict_one``; elsewhere
(or with ``OLUC_NATIVE=0``) the numpy stacks of :mod:`models.infer` compute the same outputs. The kernel takes the
networks as data, so one build serves every model: it is compiled on first use into a cache folder
(``OLUC_CACHE_DIR``, else ``$XDG_CACHE_HOME/oluc``, else ``~/.cache/oluc``), under a name that hashes the source,
the compiler and the flags and the processor (``-march=native`` code must not run on another CPU), written to a
temporary file and renamed so that two processes building at once do not read a half-written library.

Why C rather than numpy for these networks: they are tiny (4 inputs, 8 to 18 units), so numpy pays a call per
layer and per activation and an activation pass over memory for every layer; in C a block of 16 rows goes through
all networks in registers and L1 cache, each weight used once per block.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import importlib.util
import logging
import os
import platform
import shutil
import subprocess
import sys
import sysconfig
import tempfile
from pathlib import Path
from typing import Any, Callable, Sequence, TypeVar

import numpy as np
from numpy.typing import NDArray

from models.infer import Head

# the result type NativeCascade.bind_one builds: a tuple subclass of seven floats (Corrected)
_TupleT = TypeVar("_TupleT", bound=tuple[float, ...])


log = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("native_kernel.c")
ONE_SOURCE = Path(__file__).with_name("native_one.c")
# -ffp-contract=fast: multiply-adds may fuse (ISO C mode forbids it by default), as BLAS does
FLAGS = ("-O3", "-march=native", "-ffp-contract=fast", "-std=c99", "-shared", "-fPIC")
N_OUT = 9  # p_los, range_los, sigma_los, range_nlos, sigma_nlos, routed range, sigma, mixture range, sigma
FEATURE_CODES = {"range_m": 0, "rss_dbm": 1, "fppl_dbm": 2, "pm_db": 3}
_ACT_CODES = {"sigmoid": 0, "relu": 1, "tanh": 2}
_OFF = ("0", "false", "no", "off")


# The one-row call keeps the GIL (PYFUNCTYPE): it takes well under a microsecond, releasing and taking the lock
# back costs about a tenth of that. The batched call (CDLL) releases it.
_ONE_PROTO = ctypes.PYFUNCTYPE(None, ctypes.c_void_p, ctypes.c_double, ctypes.c_double, ctypes.c_double,
                               ctypes.c_int, ctypes.c_void_p)


class _Model(ctypes.Structure):
    _fields_ = [
        ("prog", ctypes.c_void_p), ("weights", ctypes.c_void_p), ("mean", ctypes.c_void_p),
        ("std", ctypes.c_void_p), ("head_offset", ctypes.c_void_p), ("feat_code", ctypes.c_void_p),
        ("n_feat", ctypes.c_int32), ("range_col", ctypes.c_int32), ("bias_los", ctypes.c_int32),
        ("bias_nlos", ctypes.c_int32), ("p_threshold", ctypes.c_double),
    ]


def _cache_dir() -> Path:
    env = os.environ.get("OLUC_CACHE_DIR")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return Path(xdg) / "oluc" if xdg else Path.home() / ".cache" / "oluc"


def _cpu_id() -> str:
    """What -march=native depends on: the processor's model and flags."""
    try:
        text = Path("/proc/cpuinfo").read_text(encoding="utf-8", errors="replace")
        lines = [ln for ln in text.splitlines() if ln.startswith(("model name", "flags", "Features"))][:2]
        return "\n".join(lines)
    except OSError:
        return platform.processor() or platform.machine()


def _own_folder(folder: Path) -> bool:
    """The folder exists (made if needed), is ours and only we can write to it: a library loaded from it runs as
    us, so none that another user could have placed there."""
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    st = folder.stat()
    return (not hasattr(os, "getuid") or st.st_uid == os.getuid()) and not st.st_mode & 0o022


def _compile(cc: str, out: Path, source: Path = SOURCE, extra: Sequence[str] = ()) -> bool:
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=out.parent)
    os.close(fd)
    try:
        for flags in (FLAGS, tuple(f for f in FLAGS if f != "-march=native")):
            res = subprocess.run([cc, *flags, *extra, "-o", tmp, str(source), "-lm"], capture_output=True,
                                 text=True, timeout=120)
            if res.returncode == 0:
                os.replace(tmp, out)
                return True
            log.debug("%s %s failed: %s", cc, " ".join(flags), res.stderr.strip()[:500])
        return False
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


@functools.cache
def _compiler() -> tuple[str, str] | None:
    """The C compiler and its version text; None where no compiler runs."""
    if sys.platform == "win32":
        return None
    cc = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc") or shutil.which("clang")
    if cc is None:
        log.info("no C compiler found: cascade inference runs on numpy")
        return None
    try:
        version = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError) as exc:
        log.info("the C compiler %s does not run (%s): cascade inference runs on numpy", cc, exc)
        return None
    return cc, version


def _built(prefix: str, sources: Sequence[Path], extra: Sequence[str] = ()) -> Path | None:
    """The shared object built from ``sources[0]`` (which may include the others), from the cache or compiled
    now; None where it cannot be had."""
    found = _compiler()
    if found is None:
        return None
    cc, version = found
    key = hashlib.sha256("\0".join([*(p.read_text(encoding="utf-8") for p in sources), cc, version,
                                    " ".join((*FLAGS, *extra)), _cpu_id()]).encode()).hexdigest()[:16]
    uid = os.getuid() if hasattr(os, "getuid") else 0
    for folder in (_cache_dir(), Path(tempfile.gettempdir()) / f"oluc-{uid}"):
        path = folder / f"{prefix}_{key}.so"
        try:
            if not _own_folder(folder):
                log.debug("not building %s in %s: not ours alone", prefix, folder)
                continue
            if path.exists() or _compile(cc, path, sources[0], extra):
                return path
        except (OSError, subprocess.SubprocessError) as exc:
            log.debug("no %s in %s: %s", prefix, folder, exc)
    return None


@functools.cache
def load_one_module() -> Any:
    """The one-measurement call as a CPython extension (``native_one.c``), or None (the ctypes call serves then)."""
    include = sysconfig.get_paths().get("include")
    if load_library() is None or not include or not Path(include, "Python.h").exists():
        return None
    path = _built("oluc_native_one", [ONE_SOURCE, SOURCE], ("-I" + include, "-I" + str(SOURCE.parent)))
    if path is None:
        log.info("the one-measurement extension did not build: the ctypes call serves")
        return None
    spec = importlib.util.spec_from_file_location("oluc_native_one", path)
    if spec is None or spec.loader is None:
        return None
    try:
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    except ImportError as exc:
        log.info("the one-measurement extension does not load (%s): the ctypes call serves", exc)
        return None
    return module


@functools.cache
def load_library() -> ctypes.CDLL | None:
    """The kernel, built if needed; None where it is switched off or cannot be built (numpy is used then)."""
    if os.environ.get("OLUC_NATIVE", "1").strip().lower() in _OFF:
        return None
    return build_library()


def build_library(extra: Sequence[str] = ()) -> ctypes.CDLL | None:
    """The kernel built with ``extra`` compiler flags (e.g. ``-DOLUC_VW=4``: the SIMD width of NEON and SSE, which
    the tests build on any machine), loaded; None where it cannot be built or loaded."""
    path = _built("oluc_kernel", [SOURCE], extra)
    if path is None:
        if _compiler() is not None:
            log.info("the C kernel did not build: cascade inference runs on numpy")
        return None
    try:
        lib = ctypes.CDLL(str(path))
    except OSError as exc:
        log.info("the C kernel does not load (%s): cascade inference runs on numpy", exc)
        return None
    ptr, c_int = ctypes.c_void_p, ctypes.c_int
    lib.oluc_batch.argtypes = [ctypes.POINTER(_Model), ptr, ctypes.c_int64, ptr]
    lib.oluc_batch.restype = c_int
    lib.oluc_limits.argtypes = [ctypes.POINTER(ctypes.c_int32), ctypes.POINTER(ctypes.c_int32)]
    lib.oluc_limits.restype = c_int
    return lib


def _program(heads: Sequence[Head]) -> tuple[NDArray[np.int32], NDArray[np.float32], NDArray[np.float64], int]:
    """Layer program, weights (each output layer scaled by its head's map over the ensemble size), the heads'
    offsets, and the widest layer."""
    prog: list[int] = [0]
    weights: list[NDArray] = []
    offsets = np.zeros(len(heads))
    widest = 0
    for k, head in enumerate(heads):
        offsets[k] = float(head.out_offset[0])
        for net in head.nets:
            prog[0] += 1
            dims = [net.n_in] + [int(w.shape[1]) for w in net.weights]
            prog += [len(net.weights), k, *dims, *(_ACT_CODES[a] for a in net.activations)]
            widest = max(widest, *dims)
            scale = float(head.out_scale[0]) / len(head.nets)
            for i, (w, b) in enumerate(zip(net.weights, net.biases)):
                last = i == len(net.weights) - 1
                weights += [(w * scale if last else w).reshape(-1), b * scale if last else b]
    return (np.asarray(prog, dtype=np.int32), np.concatenate(weights).astype(np.float32), offsets, widest)


class NativeCascade:
    """The cascade's five heads and its outputs on the C kernel.

    heads: NLoS logit, LoS and NLoS target, LoS and NLoS log sigma, one output each (as
    :meth:`CascadeModel._heads` gives them). features: the model's feature names; bias: per class whether the
    regressor predicts the bias (range = raw - y) or the range.
    """

    def __init__(self, lib: ctypes.CDLL, heads: Sequence[Head], mean: NDArray[np.float64], std: NDArray[np.float64],
                 *, features: Sequence[str], bias: tuple[bool, bool], p_threshold: float, mixture: bool) -> None:
        if len(heads) != 5 or any(h.n_out != 1 for h in heads):
            raise ValueError("the kernel takes five heads of one output each")
        max_w, max_f = ctypes.c_int32(), ctypes.c_int32()
        pad = lib.oluc_limits(ctypes.byref(max_w), ctypes.byref(max_f))
        prog, weights, offsets, widest = _program(heads)
        weights = np.concatenate([weights, np.zeros(pad, np.float32)])  # the one-row path reads past the end
        uncoded = [f for f in features if f not in FEATURE_CODES]
        if uncoded:
            raise ValueError(f"the kernel does not compute feature(s) {uncoded}")
        if widest > max_w.value or len(features) > max_f.value:
            raise ValueError(f"a layer of {widest} units or {len(features)} features exceeds the kernel's limits")
        self._lib = lib
        # The struct points into these arrays: they live as long as this object.
        self._arrays = (prog, weights, np.ascontiguousarray(mean, np.float64), np.ascontiguousarray(std, np.float64),
                        offsets, np.asarray([FEATURE_CODES[f] for f in features], dtype=np.int32))
        ptrs = [a.ctypes.data for a in self._arrays]
        self._model = _Model(*ptrs, len(features), list(features).index("range_m"), int(bias[0]), int(bias[1]),
                             float(p_threshold))
        self._ref = ctypes.byref(self._model)
        self._mixture = int(mixture)
        # One call: plain addresses convert fastest, and a numpy buffer's tolist() is the cheapest way out.
        self._out = np.zeros(7)
        self._one = functools.partial(_ONE_PROTO(("oluc_one", lib)), ctypes.addressof(self._model))
        self._out_addr = self._out.ctypes.data
        self.n_features = len(features)

    def forward(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """(N, F) raw features -> (9, N) outputs (see N_OUT); a row with a non-finite feature gives NaN."""
        x = np.ascontiguousarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.n_features:
            raise ValueError(f"expected an (N, {self.n_features}) feature matrix, got shape {x.shape}")
        out = np.empty((N_OUT, x.shape[0]), dtype=np.float64)
        if self._lib.oluc_batch(self._ref, x.ctypes.data, x.shape[0], out.ctypes.data) != 0:
            raise ValueError("the model does not fit the C kernel")
        return out

    def bind_one(self, result_type: type[_TupleT]) -> Callable[[float, float, float], _TupleT]:
        """(range_m, rss_dbm, fppl_dbm) -> ``result_type`` (a 7-tuple type, e.g. Corrected) of
        :meth:`forward_one`'s values, through the CPython extension where it builds. The callable holds this object's
        kernel model: keep this object alive while it is used."""
        module = load_one_module()
        if module is None:
            # what NamedTuple._make does, and what the extension does in C
            return lambda r, s, f: tuple.__new__(result_type, self.forward_one(r, s, f))
        return functools.partial(module.one, ctypes.addressof(self._model), self._mixture, result_type)

    def forward_one(self, range_m: float, rss_dbm: float, fppl_dbm: float) -> list[float]:
        """One measurement -> its seven Corrected values. Not thread-safe (one output buffer)."""
        self._one(range_m, rss_dbm, fppl_dbm, self._mixture, self._out_addr)
        return self._out.tolist()
