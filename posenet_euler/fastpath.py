"""Opt-in fast paths for a Net: channels_last, torch.compile, AMP autocast, cudnn.benchmark.

None of them is Caffe-faithful bit for bit: the default (everything off, float32, NCHW, eager) is
the reproduction mode.  Each option changes the arithmetic only by rounding (different convolution
algorithms, fused kernels, or bf16/fp16 products for AMP), and :meth:`FastPath.apply` logs every
option it enables, so a run never differs silently.

>>> fp = FastPath(channels_last=True, amp="bf16")            # doctest: +SKIP
>>> run = fp.apply(net)                                       # net.forward, possibly compiled
>>> with fp.autocast():                                       # doctest: +SKIP
...     run(data=x, label=y)
>>> if fp.backward(net.loss, net.learnable_params()):         # fp16: loss scaling, skip on inf
...     solver.apply_update()
"""
from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass

from . import log
from .errors import ConfigError

# torch is imported where it is used: the CLI registers these flags at start-up, and
# `predict --onnx` runs without torch installed.
AMP_DTYPES = {"bf16": "bfloat16", "bfloat16": "bfloat16",
              "fp16": "float16", "float16": "float16", "half": "float16"}


def compile_available() -> tuple[bool, str]:
    """(usable, why not): torch.compile needs torch >= 2.0 and, for inductor on CPU, a C++ compiler."""
    import torch
    if not hasattr(torch, "compile"):
        return False, f"torch {torch.__version__} has no torch.compile"
    import importlib
    import shutil
    try:
        dynamo = importlib.import_module("torch._dynamo")
    except Exception as exc:  # pragma: no cover - broken installs only
        return False, f"torch._dynamo does not import: {exc}"
    if hasattr(dynamo, "is_dynamo_supported"):
        try:
            dynamo.is_dynamo_supported()
        except Exception as exc:
            return False, str(exc)
    if not any(shutil.which(c) for c in ("c++", "g++", "clang++", "cc", "gcc")):
        return False, "no C++ compiler on PATH (inductor needs one to compile CPU kernels)"
    return True, ""


def _to_channels_last(t):
    import torch
    if torch.is_tensor(t) and t.dim() == 4:
        return t.contiguous(memory_format=torch.channels_last)
    return t


@dataclass
class FastPath:
    """Which fast paths to use.  ``amp`` is None (float32), "bf16" or "fp16"."""

    channels_last: bool = False
    compile: bool = False
    amp: str | None = None
    cudnn_benchmark: bool = False
    compile_mode: str | None = None     # torch.compile(mode=...): None, "reduce-overhead", ...

    def __post_init__(self):
        if self.amp in ("", "none", "fp32", "float32"):
            self.amp = None
        if self.amp is not None and self.amp not in AMP_DTYPES:
            raise ConfigError(f"--amp '{self.amp}': use bf16 or fp16 (or leave it out for float32)")
        self._device = None                # torch.device("cpu") until apply() says otherwise
        self._scale = 2.0 ** 16            # fp16 dynamic loss scale, as torch.amp.GradScaler starts
        self._good_steps = 0
        self.skipped_steps = 0

    # -- description ------------------------------------------------------------------------------
    @property
    def enabled(self) -> bool:
        return bool(self.channels_last or self.compile or self.amp or self.cudnn_benchmark)

    @property
    def amp_dtype(self) -> torch.dtype | None:
        import torch
        return getattr(torch, AMP_DTYPES[self.amp]) if self.amp else None

    def describe(self) -> str:
        parts = []
        if self.channels_last:
            parts.append("channels_last")
        if self.compile:
            parts.append("compile" + (f"({self.compile_mode})" if self.compile_mode else ""))
        if self.amp:
            parts.append(f"amp {self.amp}")
        if self.cudnn_benchmark:
            parts.append("cudnn.benchmark")
        return "+".join(parts) if parts else "fp32 (Caffe-faithful default)"

    @classmethod
    def from_args(cls, args) -> "FastPath":
        """From the flags :func:`add_arguments` defines (missing attributes count as off)."""
        return cls(channels_last=bool(getattr(args, "channels_last", False)),
                   compile=bool(getattr(args, "compile", False)),
                   amp=getattr(args, "amp", None),
                   cudnn_benchmark=bool(getattr(args, "cudnn_benchmark", False)))

    # -- applying ---------------------------------------------------------------------------------
    def apply(self, net):
        """Prepare ``net`` (in place: memory format) and return the callable to run its forward:
        ``run(**inputs)`` returns what ``net.forward`` returns and sets ``net.blobs`` / ``net.loss``.
        With nothing enabled it is ``net`` itself."""
        import torch
        dev = net.device() if hasattr(net, "device") else next(net.parameters()).device
        self._device = torch.device(dev)
        if not self.enabled:
            log.info("Fast paths: none (float32, NCHW, eager: the Caffe-faithful default)")
            return net
        notes = []
        if self.channels_last:
            net.to(memory_format=torch.channels_last)
            notes.append("channels_last memory format for 4-D weights and inputs")
        if self.cudnn_benchmark:
            if self._device.type == "cuda":
                torch.backends.cudnn.benchmark = True
                notes.append("cudnn.benchmark (autotuned convolution algorithms)")
            else:
                notes.append("cudnn.benchmark asked but the net is on the CPU: no effect")
        if self.amp:
            if self._device.type == "cpu" and self.amp_dtype == torch.float16:
                notes.append("amp fp16 on the CPU: slow and imprecise on most CPUs, prefer bf16")
            elif self._device.type == "cpu":
                notes.append("amp bf16 autocast on the CPU (fast only with AVX512-BF16/AMX)")
            else:
                notes.append(f"amp {self.amp} autocast"
                             + (" with dynamic loss scaling" if self.amp_dtype == torch.float16
                                else ""))
        fn = net
        if self.compile:
            ok, why = compile_available()
            if not ok:
                raise ConfigError(f"--compile: torch.compile is not usable here: {why}")
            fn = torch.compile(net, mode=self.compile_mode)
            notes.append("torch.compile of the net's forward (first iterations compile, slowly; "
                         "Dropout masks come from torch's global RNG, not the layers' seeded "
                         "streams, so TRAIN runs do not repeat eager runs mask for mask)")
        log.info("Fast paths enabled (results differ from the float32 default by rounding, and "
                 "where said by random stream): "
                 + "; ".join(notes))
        if self.channels_last:
            inner = fn

            def run(**inputs):
                return inner(**{k: _to_channels_last(v) for k, v in inputs.items()})

            run.net = net
            return run
        return fn

    def inputs(self, inputs: dict) -> dict:
        """``inputs`` in the memory format the net was prepared for."""
        if not self.channels_last:
            return inputs
        return {k: _to_channels_last(v) for k, v in inputs.items()}

    def autocast(self, device: str | torch.device | None = None):
        """The autocast context for forward passes (a no-op context without ``amp``)."""
        if not self.amp:
            return contextlib.nullcontext()
        import torch
        dev = torch.device(device if device is not None else (self._device or "cpu"))
        return torch.autocast(device_type=dev.type, dtype=self.amp_dtype)

    # -- backward with fp16 loss scaling ------------------------------------------------------------
    def backward(self, loss: torch.Tensor, params) -> bool:
        """``loss.backward()``; with fp16 AMP the loss is scaled and the diffs unscaled afterwards.
        Returns False when the step must be skipped (fp16 overflow: the diffs held inf/nan; the
        scale is then halved, every diff cleared), True otherwise.  Diffs already accumulated
        (earlier ``iter_size`` passes, unscaled already) are set aside so only this pass's are
        unscaled, then added back."""
        import torch
        if self.amp_dtype != torch.float16:
            loss.backward()
            return True
        params = list(params)
        kept = [p.grad for p in params]
        for p in params:
            p.grad = None
        (loss.float() * self._scale).backward()      # an fp16 loss times 2**16 overflows itself
        grads = [p.grad for p in params if p.grad is not None]
        finite = True
        if grads:
            total = torch.stack([g.float().abs().sum() for g in grads]).sum()
            finite = math.isfinite(float(total))
        if not finite:
            self._scale /= 2.0
            self._good_steps = 0
            self.skipped_steps += 1
            log.warning(f"fp16 loss scaling: inf/nan in the diffs, update skipped, scale now "
                        f"{self._scale:g}")
            for p in params:
                p.grad = None
            return False
        torch._foreach_mul_(grads, 1.0 / self._scale)
        for p, g in zip(params, kept):
            if g is not None:
                p.grad = g if p.grad is None else p.grad.add_(g)
        self._good_steps += 1
        if self._good_steps >= 2000:
            self._scale *= 2.0
            self._good_steps = 0
        return True


def add_arguments(p) -> None:
    """The fast-path flags, for a subcommand's parser (``train``, ``time``)."""
    p.add_argument("--channels-last", dest="channels_last", action="store_true",
                   help="channels_last memory format (faster convolutions on GPUs and recent CPUs)")
    p.add_argument("--compile", action="store_true", help="torch.compile the net's forward")
    p.add_argument("--amp", choices=["bf16", "fp16"],
                   help="mixed precision autocast (not Caffe-faithful; default float32)")
    p.add_argument("--cudnn-benchmark", dest="cudnn_benchmark", action="store_true",
                   help="let cuDNN autotune convolution algorithms (GPU)")


def to_argv(args) -> list[str]:
    """The fast-path flags of parsed ``args`` as ``posenet-euler train`` arguments (for the
    commands that run ``train`` as a child: run, demo, sweep, multi-process training)."""
    out = [f"--{flag.replace('_', '-')}" for flag in ("channels_last", "compile", "cudnn_benchmark")
           if getattr(args, flag, False)]
    if getattr(args, "amp", None):
        out.append(f"--amp={args.amp}")
    return out
