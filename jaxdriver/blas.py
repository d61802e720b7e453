"""Matrix products through scipy's OpenBLAS on the CPU.

XLA's CPU matrix product for float64 runs at about a
third of OpenBLAS's speed on this project's machines: 123 x 123 times 123 x 170, one
core, 0.50 ms against 0.18 ms; 170^3 0.88 against 0.34 ms. The model's cost is such
products (doubling, Riccati steps, Markov parameters), so ``matmul`` sends the large
ones to the ``dgemm`` that scipy exports (``scipy.linalg.cython_blas``, the library
jaxlib's own LAPACK calls use), through an XLA FFI handler written with ``ctypes``: no
compiled extension. The handler runs a few lines of Python (the GIL held for
microseconds, released during ``dgemm``), so it pays only on products of some size,
and the GIL must be free while a computation runs (it is while JAX waits for results).
Elsewhere (other backends, other dtypes, small products, ``JAXDRIVER_BLAS=0``) it is
``jnp.matmul``.
Gradients by ``custom_vjp`` (reverse mode; no forward mode).
Measured and not taken: the inverses and solves through LAPACK the same way (``dgetrf``
and ``dgetri`` from ``scipy.linalg.cython_lapack``; a solve as the inverse times the
right-hand sides). On a diagonally dominant matrix of 123 x 123 that inverse took 0.73
ms against XLA's 1.45, but on the doubling's own matrices 1.1 against 1.2-1.4 ms (the
LU's pivoting is the cost, in LAPACK as in XLA), and a population of 20 over the 14
trials was no faster (best 294 against 285 ms per member, median 311 against 308). Nor
one handler per product shape, reading the call frame by offsets: ~17 microseconds a
call either way (a 4 x 4 product in a loop), the cost being ctypes' callback and XLA's
dispatch rather than the frame's reading; a 14-trial prediction makes ~750 calls.
From an XLA worker thread each call also cost a Python thread state, which ctypes made
and deleted around it (with an mmap and munmap of its 16 KiB frame stack): the handler
now keeps one per thread. With that, on an AMD EPYC machine (2026-12-20), XLA's own
product ran about as fast as this one on both devices (123 x 123 times 123 x 170 in a
loop: 127 against 135 microseconds a pair), and a population of 16 with
``JAXDRIVER_BLAS=0`` took the same time (four alternated pairs of processes: 65-78
against 64-85 ms a member): the gap above depends on the machine.
"""

from __future__ import annotations

import ctypes as C
import math
import os
import threading
import warnings

import jax
import jax.numpy as jnp
import numpy as np

# Products below this many multiply-adds stay in XLA: the handler's overhead (~10-20
# microseconds) would eat the gain.
MIN_FLOPS = 48**3
_TARGET = "jaxdriver_dgemm"


class _ExtensionBase(C.Structure):
    pass


_ExtensionBase._fields_ = [("struct_size", C.c_size_t), ("type", C.c_int),
                           ("next", C.POINTER(_ExtensionBase))]


class _ApiVersion(C.Structure):
    _fields_ = [("struct_size", C.c_size_t), ("extension_start", C.c_void_p),
                ("major", C.c_int), ("minor", C.c_int)]


class _Metadata(C.Structure):
    _fields_ = [("struct_size", C.c_size_t), ("api_version", _ApiVersion),
                ("traits", C.c_uint32)]


class _MetadataExtension(C.Structure):
    _fields_ = [("base", _ExtensionBase), ("metadata", C.POINTER(_Metadata))]


class _Buffers(C.Structure):  # XLA_FFI_Args and XLA_FFI_Rets
    _fields_ = [("struct_size", C.c_size_t), ("extension_start", C.c_void_p),
                ("size", C.c_int64), ("types", C.c_void_p),
                ("buffers", C.POINTER(C.c_void_p))]


class _Attrs(C.Structure):
    _fields_ = [("struct_size", C.c_size_t), ("extension_start", C.c_void_p),
                ("size", C.c_int64), ("types", C.c_void_p), ("names", C.c_void_p),
                ("attrs", C.c_void_p)]


class _CallFrame(C.Structure):
    _fields_ = [("struct_size", C.c_size_t),
                ("extension_start", C.POINTER(_ExtensionBase)),
                ("api", C.c_void_p), ("ctx", C.c_void_p), ("stage", C.c_int),
                ("args", _Buffers), ("rets", _Buffers), ("attrs", _Attrs),
                ("future", C.c_void_p)]


class _Buffer(C.Structure):
    _fields_ = [("struct_size", C.c_size_t), ("extension_start", C.c_void_p),
                ("dtype", C.c_int), ("data", C.c_void_p), ("rank", C.c_int64),
                ("dims", C.POINTER(C.c_int64))]


_METADATA_EXTENSION = 1  # XLA_FFI_Extension_Metadata
_EXECUTE = 3  # XLA_FFI_ExecutionStage_EXECUTE
_OK = None  # a null XLA_FFI_Error*
_HANDLER = C.CFUNCTYPE(C.c_void_p, C.POINTER(_CallFrame))
_keep: list = []  # the ctypes objects XLA holds pointers to
_state: bool | None = None  # whether the handler is registered and checked (_available)
_pinned_threads: list[int] = []  # threads whose Python thread state the handler keeps


def _capsule_api():
    """Python's capsule functions with their C prototypes."""
    api = C.pythonapi
    api.PyCapsule_GetName.restype = C.c_char_p
    api.PyCapsule_GetName.argtypes = [C.py_object]
    api.PyCapsule_GetPointer.restype = C.c_void_p
    api.PyCapsule_GetPointer.argtypes = [C.py_object, C.c_char_p]
    api.PyCapsule_New.restype = C.py_object
    api.PyCapsule_New.argtypes = [C.c_void_p, C.c_char_p, C.c_void_p]
    return api


def _register() -> None:
    from scipy.linalg import cython_blas

    api = _capsule_api()
    scipy_dgemm = cython_blas.__pyx_capi__["dgemm"]
    i, d = C.POINTER(C.c_int), C.POINTER(C.c_double)
    dgemm = C.CFUNCTYPE(None, C.c_char_p, C.c_char_p, i, i, i, d, C.c_void_p, i,
                        C.c_void_p, i, d, C.c_void_p, i)(
        api.PyCapsule_GetPointer(scipy_dgemm, api.PyCapsule_GetName(scipy_dgemm)))
    one, zero, no = C.c_double(1.0), C.c_double(0.0), b"N"
    api.PyGILState_Ensure.restype = C.c_int
    local = threading.local()  # per Python thread state

    def handler(frame_ptr):
        # ctypes gives an XLA worker thread a new Python thread state for each call and
        # deletes it after, and with it the frame stack (an mmap and munmap of 16 KiB, a
        # TLB shootdown of every core): one more reference to it keeps it for the
        # thread's life. A population of 16 on both devices, three alternated pairs of
        # processes: 77-86 -> 63-74 ms a member (system time 12 % -> 2 % of the CPU's).
        if not hasattr(local, "pinned"):
            api.PyGILState_Ensure()  # never released, on purpose
            local.pinned = True
            _pinned_threads.append(threading.get_ident())
        frame = frame_ptr.contents
        ext = frame.extension_start
        if ext:  # XLA asks which FFI version the handler speaks
            if ext.contents.type == _METADATA_EXTENSION:
                meta = C.cast(ext, C.POINTER(_MetadataExtension)).contents.metadata.contents
                meta.api_version.major, meta.api_version.minor, meta.traits = 0, 1, 0
            return _OK
        if frame.stage != _EXECUTE:
            return _OK
        a = C.cast(frame.args.buffers[0], C.POINTER(_Buffer)).contents
        b = C.cast(frame.args.buffers[1], C.POINTER(_Buffer)).contents
        c = C.cast(frame.rets.buffers[0], C.POINTER(_Buffer)).contents
        r = a.rank
        m, k, n = a.dims[r - 2], a.dims[r - 1], b.dims[r - 1]
        batch = math.prod(a.dims[j] for j in range(r - 2))
        cm, ck, cn = C.c_int(m), C.c_int(k), C.c_int(n)
        # Row-major C = A B is column-major C' = B' A': the buffers as they are.
        for j in range(batch):
            dgemm(no, no, cn, cm, ck, one, b.data + 8 * j * k * n, cn,
                  a.data + 8 * j * m * k, ck, zero, c.data + 8 * j * m * n, cn)
        return _OK

    fn = _HANDLER(handler)
    cap = api.PyCapsule_New(C.cast(fn, C.c_void_p).value, b"xla._CUSTOM_CALL_TARGET", None)
    jax.ffi.register_ffi_target(_TARGET, cap, platform="cpu", api_version=1)
    _keep.extend([fn, cap, dgemm, one, zero])


def _blas_matmul(a, b):
    out = jax.ShapeDtypeStruct(a.shape[:-1] + b.shape[-1:], a.dtype)
    return jax.ffi.ffi_call(_TARGET, out, vmap_method="broadcast_all")(a, b)


def _available() -> bool:
    """Register the handler once and check it on one product against numpy (a changed
    FFI layout would otherwise give wrong numbers silently); ``JAXDRIVER_BLAS=0``, or a
    failed check (with a warning), leaves every product to XLA."""
    global _state
    if _state is None:
        _state = False
        if os.environ.get("JAXDRIVER_BLAS", "1") != "0":
            try:
                _register()
                rng = np.random.default_rng(0)
                a, b = rng.standard_normal((2, 3, 5)), rng.standard_normal((2, 5, 4))
                cpu = jax.devices("cpu")[0]
                with jax.ensure_compile_time_eval():  # first called while tracing
                    got = np.asarray(jax.jit(jax.vmap(_blas_matmul))(
                        jax.device_put(a, cpu), jax.device_put(b, cpu)))
                _state = bool(np.allclose(got, a @ b, rtol=1e-13, atol=1e-13))
                if not _state:
                    warnings.warn("jaxdriver.blas: the OpenBLAS product check failed; "
                                  "using XLA's matrix products", stacklevel=2)
            except Exception as err:  # noqa: BLE001 (any failure: fall back, say why)
                warnings.warn(f"jaxdriver.blas: OpenBLAS products unavailable ({err}); "
                              "using XLA's matrix products", stacklevel=2)
    return _state


@jax.custom_vjp
def _matmul(a, b):
    return jax.lax.platform_dependent(a, b, cpu=_blas_matmul, default=jnp.matmul)


def _matmul_fwd(a, b):
    return _matmul(a, b), (a, b)


def _matmul_bwd(res, g):
    a, b = res
    return matmul(g, b.T), matmul(a.T, g)


_matmul.defvjp(_matmul_fwd, _matmul_bwd)


def matmul(a, b):
    """``a @ b`` for 2-D arrays; large float64 products through OpenBLAS on the CPU."""
    a, b = jnp.asarray(a), jnp.asarray(b)
    if (a.ndim != 2 or b.ndim != 2 or a.dtype != np.float64 or b.dtype != np.float64
            or a.shape[0] * a.shape[1] * b.shape[1] < MIN_FLOPS or not _available()):
        return a @ b
    return _matmul(a, b)
