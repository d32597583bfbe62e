"""A GPU for a CPU-only torch build, so tests can prove device placement without one.

`fakegpu:0` is torch's PrivateUse1 backend, registered from Python: a tensor there is an `OnDevice`
wrapper around a CPU tensor that holds its values. Every aten op on such tensors runs on the CPU values,
after the check a CUDA kernel makes: all tensor arguments on one device, except CPU scalars (0-dim),
CPU index tensors, and copies between devices. So a tensor the code makes on the CPU and then mixes
with the model's raises `DeviceMismatch` here as it would raise on a GPU, and `.numpy()` of a device
tensor raises as CUDA's does. What this cannot see: CUDA's own numerics and streams; NCCL.

Its memory is counted as a GPU's: the distinct storages of live device tensors, against a total of
FAKE_GPU_MEMORY_MB (default 2048) and the cap `set_per_process_memory_fraction` sets, past which an
allocation raises torch.OutOfMemoryError as CUDA's caching allocator does (which counts its cached
blocks too, so a real GPU runs out a little earlier). FAKE_GPU_SCALE (default 1) counts each byte that
many times: a test's tiny model then needs a share of whole megabytes, as a vehicle's does.

Registering a backend cannot be undone, and makes torch.accelerator report one, so it happens only in
processes that import this module (tests/train/fake_gpu_child.py), never in the pytest process.
"""

from __future__ import annotations

import os
import weakref
from typing import Any

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten, tree_map, tree_unflatten
from torch.utils.backend_registration import _setup_privateuseone_for_python_backend

CPU = torch.device("cpu")
aten = torch.ops.aten


class DeviceMismatch(RuntimeError):
    pass


MB = 1024 ** 2


class _Memory:
    """The bytes device tensors hold (a view shares its base's storage: counted once), peak and cap."""

    def __init__(self, total: int) -> None:
        self.total = self.limit = total
        self.allocated = self.peak = 0
        self.live: dict[int, list[int]] = {}  # storage address -> [bytes, device tensors on it]

    def hold(self, tensor: torch.Tensor, elem: torch.Tensor) -> None:
        storage = elem.untyped_storage()
        ptr, size = storage.data_ptr(), storage.nbytes() * SCALE
        if not ptr or not size:
            return
        entry = self.live.get(ptr)
        if entry is None:
            if self.allocated + size > self.limit:
                raise torch.OutOfMemoryError(f"fakegpu out of memory. Tried to allocate {size / MB:.2f} MiB; "
                                             f"{self.allocated / MB:.2f} MiB allocated of a {self.limit / MB:.2f} MiB cap")
            entry = self.live[ptr] = [size, 0]
            self.allocated += size
            self.peak = max(self.peak, self.allocated)
        entry[1] += 1
        weakref.finalize(tensor, self._release, ptr)

    def _release(self, ptr: int) -> None:
        entry = self.live[ptr]
        entry[1] -= 1
        if not entry[1]:
            del self.live[ptr]
            self.allocated -= entry[0]


SCALE = int(os.environ.get("FAKE_GPU_SCALE", "1"))
MEMORY = _Memory(int(float(os.environ.get("FAKE_GPU_MEMORY_MB", "2048")) * MB))


class _Module:
    """torch.fakegpu: what torch asks of a device module (fork_rng asks for RNG state), and the memory calls
    of torch.cuda that edge-omen makes (train/device_memory.py)."""

    _gen = torch.Generator()

    def is_initialized(self) -> bool:
        return True

    def is_available(self) -> bool:
        return True

    def current_device(self) -> int:
        return 0

    def device_count(self) -> int:
        return 1

    def _is_in_bad_fork(self) -> bool:
        return False

    def manual_seed(self, seed: int) -> None:
        self._gen.manual_seed(seed)

    manual_seed_all = manual_seed

    def get_rng_state(self, device: Any = None) -> torch.Tensor:
        return self._gen.get_state()

    def set_rng_state(self, state: torch.Tensor, device: Any = None) -> None:
        self._gen.set_state(state)

    def mem_get_info(self, device: Any = None) -> tuple[int, int]:
        return MEMORY.total - MEMORY.allocated, MEMORY.total

    def set_per_process_memory_fraction(self, fraction: float, device: Any = None) -> None:
        MEMORY.limit = int(fraction * MEMORY.total)

    def max_memory_allocated(self, device: Any = None) -> int:
        return MEMORY.peak

    def empty_cache(self) -> None:
        pass


_setup_privateuseone_for_python_backend(rename="fakegpu", backend_module=_Module())
DEVICE = torch.device("fakegpu", 0)


class OnDevice(torch.Tensor):
    """A tensor on fakegpu:0; `.elem` holds its values on the CPU."""

    elem: torch.Tensor

    @staticmethod
    def __new__(cls, elem: torch.Tensor) -> OnDevice:
        r = torch.Tensor._make_wrapper_subclass(cls, elem.shape, strides=elem.stride(),  # type: ignore[attr-defined]
                                                storage_offset=elem.storage_offset(), dtype=elem.dtype,
                                                layout=elem.layout, device=DEVICE, requires_grad=elem.requires_grad)
        r.elem = elem
        MEMORY.hold(r, elem)
        return r

    def __repr__(self) -> str:  # type: ignore[override]
        return f"OnDevice({self.elem!r})"

    def tolist(self) -> Any:  # a device-to-host copy, as on CUDA
        return self.elem.tolist()

    def numpy(self, *args: Any, **kwargs: Any) -> Any:
        raise TypeError("can't convert fakegpu:0 device type tensor to numpy. Use Tensor.cpu() to copy the tensor "
                        "to host memory first.")

    @classmethod
    def __torch_dispatch__(cls, func: Any, types: Any, args: Any = (), kwargs: Any = None) -> Any:
        return _run(func, args, kwargs or {})


ANY_DEVICE = {aten.copy_.default, aten._to_copy.default, aten._local_scalar_dense.default}
INDEXING = {aten.index.Tensor, aten.index_put_.default, aten.index_put.default, aten._index_put_impl_.default}


def _run(func: Any, args: Any, kwargs: dict[str, Any]) -> Any:
    """Check the devices as a CUDA kernel would, run the op on the CPU values, wrap what it returns."""
    leaves, spec = tree_flatten((args, kwargs))
    # indices may stay on the CPU; values must be on self's device or a CPU scalar
    checked = tree_flatten((args[:1], args[2:], kwargs))[0] if func in INDEXING else leaves
    on_device = any(isinstance(x, OnDevice) for x in checked)
    if on_device and func not in ANY_DEVICE and any(
            isinstance(x, torch.Tensor) and not isinstance(x, OnDevice) and x.dim() > 0 for x in checked):
        raise DeviceMismatch(f"Expected all tensors to be on the same device, but found at least two devices, "
                             f"fakegpu:0 and cpu! ({func})")
    inputs = {id(x.elem): x for x in leaves if isinstance(x, OnDevice)}
    args, kwargs = tree_unflatten([x.elem if isinstance(x, OnDevice) else x for x in leaves], spec)
    if kwargs.get("device") is not None:  # factories and .to(): the device they name
        on_device = torch.device(kwargs["device"]).type == DEVICE.type
        kwargs = dict(kwargs, device=CPU)
    if func is aten.copy_.default:
        on_device = id(args[0]) in inputs
    out = func(*args, **kwargs)

    def wrap(o: Any) -> Any:
        if not isinstance(o, torch.Tensor) or isinstance(o, OnDevice):
            return o
        if id(o) in inputs:  # an in-place op returns its argument: the same wrapper
            return inputs[id(o)]
        return OnDevice(o) if on_device else o

    return wrap(out) if isinstance(out, torch.Tensor) else tree_map(wrap, out)


class FakeGpu(TorchDispatchMode):
    """While active, factories and .to() that name fakegpu make OnDevice tensors; Module.to(DEVICE) makes
    new OnDevice parameters (torch's own swap needs a C++ device guard)."""

    def __torch_dispatch__(self, func: Any, types: Any, args: Any = (), kwargs: Any = None) -> Any:
        return _run(func, args, kwargs or {})

    def __enter__(self) -> FakeGpu:
        self._overwrite = torch.__future__.get_overwrite_module_params_on_conversion()
        torch.__future__.set_overwrite_module_params_on_conversion(True)
        return super().__enter__()

    def __exit__(self, *exc: Any) -> None:
        torch.__future__.set_overwrite_module_params_on_conversion(self._overwrite)
        super().__exit__(*exc)


# Tensors made from data (torch.tensor([...], device=...), Tensor.new_tensor) are built below the Python
# dispatch layer, so they reach the backend's own kernels: allocation and copy, which these provide.
_lib = torch.library.Library("aten", "IMPL")


def _empty_strided(size: Any, stride: Any, dtype: Any = None, layout: Any = None, device: Any = None,
                   pin_memory: Any = None) -> OnDevice:
    return OnDevice(torch.empty_strided(size, stride, dtype=dtype, layout=layout, device=CPU))


def _empty(size: Any, dtype: Any = None, layout: Any = None, device: Any = None, pin_memory: Any = None,
           memory_format: Any = None) -> OnDevice:
    return OnDevice(torch.empty(size, dtype=dtype, layout=layout, device=CPU, memory_format=memory_format))


def _copy(self: OnDevice, src: torch.Tensor, non_blocking: bool = False) -> OnDevice:
    self.elem.copy_(src.elem if isinstance(src, OnDevice) else src)
    return self


_lib.impl("empty_strided", _empty_strided, "PrivateUse1")
_lib.impl("empty.memory_format", _empty, "PrivateUse1")
_lib.impl("copy_", _copy, "PrivateUse1")
