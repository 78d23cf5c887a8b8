"""Hand-written CPU kernels for the frozen net's conv layers (`small_conv.cpp`), built once.

Every 3×3 stride-2 convolution and transpose of the Tool-Net: the few-channel ones at 64 → 8 px
on parity planes, the 16–64-channel ones at ≤ 16 px channels innermost, and a whole encoder or
decoder stack in one call (`stack`), a few images at a time through every layer.

Why: the 3×3 stride-2 convolutions with 1–16 channels at 64 → 8 px and their transposes were
≈ 60 % of the optimiser's time at 1–5 % of the FMA peak in every PyTorch CPU kernel; the
AVX2 + FMA kernels in `small_conv.cpp` run them at 25–40 GFLOP/s on one core
(docs/optimizer.md, "The hot path").

Why a plain shared library through ctypes and not `torch.utils.cpp_extension`: the kernels take
raw float pointers and need nothing of torch, so one `g++` call builds them in ≈ 2 s (an
extension that includes torch's headers took tens of seconds and wants ninja); ctypes releases
the GIL during the call, so the optimiser's worker threads run them side by side. No OpenMP:
the chunks already go to worker threads (rows.py), and a second OpenMP runtime beside torch's
would be a risk for nothing.

Built once per source, flags and compiler into a cache directory (`TOOLSTUDIO_KERNEL_CACHE`, else
~/.cache/toolstudio/kernels); two processes building at once each write their own temporary file
and move it into place atomically, so neither sees a half-written library and no lock is needed.
Where they cannot run (not x86-64 with AVX2 and FMA, no compiler, a failed build,
`TOOLSTUDIO_KERNELS=0`) PyTorch's kernels run instead, with the reason in `status()`.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

ENV = "TOOLSTUDIO_KERNELS"  # "0": PyTorch's kernels only; unset or "1": these where they build
CACHE_ENV = "TOOLSTUDIO_KERNEL_CACHE"
SOURCE = Path(__file__).with_name("small_conv.cpp")
FLAGS = ("-O3", "-mavx2", "-mfma", "-std=c++17", "-shared", "-fPIC")
BUILD_TIMEOUT_S = 120
NONE, RELU, SIGMOID = 0, 1, 2  # a layer's activation; as a gate, its derivative (small_conv.cpp)
SMALL_MAX_W = 16  # layers whose input is at most this wide run channels innermost (ts_small_s2)
_SMALL_MAX_PACK_W = 64  # the widest row that kernel repacks (its row buffer)


@dataclass
class _State:
    wanted: bool | None = None  # None: read ENV
    tried: bool = False
    lib: ctypes.CDLL | None = None
    reason: str = "not built yet"


_state = _State()


def use_kernels(on: bool | None) -> None:
    """Ask for these kernels (True), PyTorch's (False) or what ENV says (None); rebuilt lazily."""
    _state.wanted, _state.tried, _state.lib = on, False, None
    _state.reason = "not built yet"


def status() -> str:
    """ "small_conv" when the kernels are in use, else "pytorch (reason)"."""
    return "small_conv" if _library() is not None else f"pytorch ({_state.reason})"


def _wanted() -> bool:
    if _state.wanted is not None:
        return _state.wanted
    return os.environ.get(ENV, "1") not in ("", "0")


def _unsupported() -> str | None:
    if not _wanted():
        return f"{ENV}=0"
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return f"not x86-64 ({platform.machine()})"
    if torch.backends.cpu.get_cpu_capability() not in ("AVX2", "AVX512"):
        return "a CPU without AVX2 / FMA"
    return None


def compiler() -> str | None:
    return os.environ.get("CXX") or shutil.which("g++") or shutil.which("c++")


def cache_dir() -> Path:
    env = os.environ.get(CACHE_ENV)
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "toolstudio" / "kernels"


_built = threading.Lock()


def _library() -> ctypes.CDLL | None:
    """The kernels, built on first use. The optimiser's chunk threads ask at once: one builds
    while the others wait, since a thread that went on with PyTorch's kernels meanwhile would
    give its chunks other rounding, and a first run would not reproduce."""
    if _state.tried:
        return _state.lib
    with _built:
        if not _state.tried:
            _state.lib = None
            reason = _unsupported()
            if reason is None:
                try:
                    _state.lib = _load(build())
                except (OSError, subprocess.SubprocessError, RuntimeError) as e:
                    reason = f"{type(e).__name__}: {str(e)[:200]}"
            _state.reason = reason or ""
            _state.tried = True
    return _state.lib


def build(source: Path = SOURCE, flags: Sequence[str] = FLAGS) -> Path:
    """The library for `source`, `flags` and the compiler: from the cache, or compiled into it.
    Shared by every hand-written library of the package (the conv kernels, `clearance.cpp`)."""
    cxx = compiler()
    if cxx is None:
        raise RuntimeError("no C++ compiler (g++ / c++ / $CXX)")
    version = subprocess.run(
        [cxx, "--version"], capture_output=True, text=True, timeout=30, check=True
    ).stdout
    key = hashlib.sha256(
        source.read_bytes() + "\0".join((*flags, cxx, version)).encode()
    ).hexdigest()[:16]
    out_dir = cache_dir()
    target = out_dir / f"{source.stem}-{key}.so"
    if target.exists():
        return target
    out_dir.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=out_dir, prefix=f".{source.stem}-", suffix=".so")
    os.close(fd)
    try:
        done = subprocess.run(
            [cxx, *flags, str(source), "-o", tmp],
            capture_output=True,
            text=True,
            timeout=BUILD_TIMEOUT_S,
        )
        if done.returncode != 0:
            raise RuntimeError(f"{cxx} failed: {done.stderr.strip()[-300:]}")
        os.replace(tmp, target)  # atomic: a concurrent build's file is replaced by an equal one
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return target


def _load(path: Path) -> ctypes.CDLL:
    lib = ctypes.CDLL(str(path))
    p, i, f = ctypes.c_void_p, ctypes.c_int, ctypes.c_float
    for fn in (lib.ts_conv_s2, lib.ts_deconv_s2):
        fn.argtypes = [p, p, i, p, p, p, i, i, i, i, i, i]
        fn.restype = i
    lib.ts_small_s2.argtypes = [p, p, i, p, p, p, i, i, i, i, i, i, i]
    lib.ts_small_s2.restype = i
    lib.ts_stack.argtypes = [p, i, i, p]
    lib.ts_stack.restype = i
    lib.ts_mse_rows.argtypes = [p, p, p, p, i, i, i, f]
    lib.ts_mse_rows.restype = None
    lib.ts_optimize_tool.argtypes = [p, p, p, i, i, i, i, i, f, f]
    lib.ts_optimize_tool.restype = None
    return lib


def _fits(
    x: torch.Tensor, w: torch.Tensor, b: torch.Tensor | None, gate: int, m: torch.Tensor | None
) -> bool:
    """Contiguous float32 CPU tensors, a gate tensor of x's shape exactly when there is a gate."""
    if (m is None) != (gate == NONE) or (m is not None and m.shape != x.shape):
        return False
    return _plain(x, w, b, m)


def _plain(*ts: torch.Tensor | None) -> bool:
    return all(
        t is None or (t.device.type == "cpu" and t.dtype == torch.float32 and t.is_contiguous())
        for t in ts
    )


def _kind(transposed: bool, w: torch.Tensor, shape: tuple[int, ...]) -> int | None:
    """Which kernel takes the layer (`_KINDS`), or None. w: (out, in, 3, 3) for a convolution,
    (in, out, 3, 3) for a transpose; shape: the input's (n, in, h, w)."""
    _, c_in, h, wd = shape
    if w.dim() != 4 or w.shape[2:] != (3, 3):
        return None
    c_out = w.shape[1] if transposed else w.shape[0]
    if w.shape[0 if transposed else 1] != c_in:
        return None
    if not transposed and (h % 2 or wd % 2):
        return None
    if _small(c_out, wd):
        return _SMALL_DECONV if transposed else _SMALL_CONV
    if wd % (8 if transposed else 16):
        return None
    return _DECONV if transposed else _CONV


def _small(c_out: int, width: int) -> bool:
    """The channels-innermost kernel takes the layer (16k output channels, a small image)."""
    return c_out % 16 == 0 and width <= min(SMALL_MAX_W, _SMALL_MAX_PACK_W)


_CONV, _DECONV, _SMALL_CONV, _SMALL_DECONV = 0, 1, 2, 3  # StackLayer.kind in small_conv.cpp
_KINDS = {  # the library function of each kind, and its last argument (transposed) if any
    _CONV: ("ts_conv_s2", ()),
    _DECONV: ("ts_deconv_s2", ()),
    _SMALL_CONV: ("ts_small_s2", (0,)),
    _SMALL_DECONV: ("ts_small_s2", (1,)),
}


def _out_shape(transposed: bool, w: torch.Tensor, shape: tuple[int, ...]) -> tuple[int, ...]:
    n, _, h, wd = shape
    if transposed:
        return (n, w.shape[1], 2 * h, 2 * wd)
    return (n, w.shape[0], h // 2, wd // 2)


def conv(
    x: torch.Tensor,
    w: torch.Tensor,
    b: torch.Tensor | None,
    act: int = NONE,
    gate: int = NONE,
    m: torch.Tensor | None = None,
) -> torch.Tensor | None:
    """act(conv2d(x·gate'(m), w, b, stride 2, padding 1)), or None when the kernel cannot take it
    (then the caller runs PyTorch's). w (out, in, 3, 3); m the gate's tensor, x's shape."""
    return _one(False, x, w, b, act, gate, m, None)


def deconv(
    y: torch.Tensor,
    w: torch.Tensor,
    b: torch.Tensor | None,
    act: int = NONE,
    gate: int = NONE,
    m: torch.Tensor | None = None,
    out: torch.Tensor | None = None,
) -> torch.Tensor | None:
    """act(conv_transpose2d(y·gate'(m), w, b, stride 2, padding 1, output padding 1)), written
    into `out` when given, or None (as `conv`). w (in, out, 3, 3)."""
    return _one(True, y, w, b, act, gate, m, out)


def _one(
    transposed: bool,
    x: torch.Tensor,
    w: torch.Tensor,
    b: torch.Tensor | None,
    act: int,
    gate: int,
    m: torch.Tensor | None,
    out: torch.Tensor | None,
) -> torch.Tensor | None:
    kind = _kind(transposed, w, tuple(x.shape)) if x.dim() == 4 else None
    if kind is None or not _fits(x, w, b, gate, m):
        return None
    shape = _out_shape(transposed, w, tuple(x.shape))
    if out is not None and (out.shape != shape or not _plain(out)):
        return None
    name, extra = _KINDS[kind]
    return _layer(name, x, m, gate, w, b, shape, act, out, *extra)


@dataclass(frozen=True)
class Step:
    """One layer of a `stack`: act(layer(x·gate'(m))), the layer a convolution (weight (out, in,
    3, 3)) or a transpose (weight (in, out, 3, 3))."""

    weight: torch.Tensor
    bias: torch.Tensor | None
    transposed: bool
    act: int = NONE
    gate: int = NONE
    m: torch.Tensor | None = None


class _StackLayer(ctypes.Structure):
    _fields_ = [
        ("kind", ctypes.c_int),
        ("cin", ctypes.c_int),
        ("cout", ctypes.c_int),
        ("h", ctypes.c_int),
        ("w", ctypes.c_int),
        ("gate", ctypes.c_int),
        ("act", ctypes.c_int),
        ("weight", ctypes.c_void_p),
        ("bias", ctypes.c_void_p),
        ("m", ctypes.c_void_p),
        ("out", ctypes.c_void_p),
    ]


_MAX_STACK = 16  # ts_stack's limit


def stack(
    x: torch.Tensor, steps: Sequence[Step], keep: bool, out: torch.Tensor | None = None
) -> list[torch.Tensor] | None:
    """The steps one after the other in one call, a group of images at a time (each layer's
    input still in cache): every step's output when `keep`, else only the last (the others
    never leave the kernel's scratch); the last into `out` when given. None when a step does not
    fit the kernels (the caller then runs layer by layer)."""
    lib = _library()
    if lib is None or not steps or len(steps) > _MAX_STACK or x.dim() != 4 or not _plain(x):
        return None
    specs = (_StackLayer * len(steps))()
    outs: list[torch.Tensor] = []
    shape = tuple(x.shape)
    for k, st in enumerate(steps):
        kind = _kind(st.transposed, st.weight, shape)
        if kind is None or not _step_fits(st, shape):
            return None
        nxt = _out_shape(st.transposed, st.weight, shape)
        last = k == len(steps) - 1
        o = out if last and out is not None else x.new_empty(nxt) if keep or last else None
        if o is not None:
            if o.shape != nxt or not _plain(o):
                return None
            outs.append(o)
        _, c_in, h, wd = shape
        ptr = _pointers(st.weight, st.bias, st.m, o)
        specs[k] = _StackLayer(kind, c_in, nxt[1], h, wd, st.gate, st.act, *ptr)
        shape = nxt
    if lib.ts_stack(x.data_ptr(), x.shape[0], len(steps), specs):
        raise MemoryError("ts_stack: no memory for the scratch")
    return outs


def _step_fits(st: Step, shape: tuple[int, ...]) -> bool:
    if st.m is not None and tuple(st.m.shape) != shape:
        return False
    return (st.m is None) == (st.gate == NONE) and _plain(st.weight, st.bias, st.m)


def _layer(
    name: str,
    x: torch.Tensor,
    m: torch.Tensor | None,
    gate: int,
    w: torch.Tensor,
    b: torch.Tensor | None,
    shape: tuple[int, ...],
    act: int,
    out: torch.Tensor | None,
    *extra: int,
) -> torch.Tensor | None:
    lib = _library()
    if lib is None:
        return None
    out = x.new_empty(shape) if out is None else out
    n, c_in, h, wd = x.shape
    ptr = _pointers(x, m, w, b, out)
    if getattr(lib, name)(ptr[0], ptr[1], gate, *ptr[2:], n, c_in, shape[1], h, wd, act, *extra):
        raise MemoryError(f"{name}: no memory for the scratch")
    return out


def mse_rows(
    pred: torch.Tensor, target: torch.Tensor, loss: torch.Tensor, scale: float, grad: bool
) -> torch.Tensor | None:
    """loss[i] = mean((pred[i] − target[i mod T])²) written into `loss` (rows of pred); returns
    scale · (pred − target) when `grad`, or an empty tensor; None when the kernel cannot take it."""
    n_tasks, hw = target.shape[0], target[0].numel()
    rows = pred.shape[0] * pred.shape[1] if pred.dim() == 4 else pred.shape[0]
    if pred.numel() != rows * hw or loss.numel() != rows or not _plain(pred, target, loss):
        return None
    lib = _library()
    if lib is None:
        return None
    g = torch.empty_like(pred) if grad else pred.new_empty(0)
    p = _pointers(pred, target, loss, g if grad else None)
    lib.ts_mse_rows(*p, rows, n_tasks, hw, scale)
    return g


def optimize_tool(
    t: torch.Tensor,
    g: torch.Tensor,
    out: torch.Tensor,
    c_add: int,
    c_del: int,
    c_scale: float,
    c_grad: float,
) -> bool:
    """Algorithm 2 on rows of (n, H, W) float32 tools into `out`; False when it cannot run."""
    if t.dim() != 3 or g.shape != t.shape or out.shape != t.shape or not _plain(t, g, out):
        return False
    lib = _library()
    if lib is None:
        return False
    n, h, w = t.shape
    lib.ts_optimize_tool(*_pointers(t, g, out), n, h, w, c_add, c_del, c_scale, c_grad)
    return True


def _pointers(*ts: torch.Tensor | None) -> list[int | None]:
    return [None if t is None else t.data_ptr() for t in ts]
