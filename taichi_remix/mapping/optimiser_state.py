"""The optimiser of mapping and BA steps, and pickling a step's owner so that a checkpoint names no
optimiser object and holds no device-bound random generator."""

import zlib
from collections.abc import Iterable

import torch

from ..backend import torch_device


def adam(params: Iterable[torch.nn.Parameter], lr: float, betas: tuple[float, float]) -> torch.optim.Adam:
    """Adam updating each parameter tensor in one fused kernel (torch's ``fused=True``): over the hash
    table (16 x 2^16 x 2 floats) a step took 6.5 ms in the per-operation form and 0.8 ms fused, on 2 CPU
    threads; a lite mapping step is about 110 ms."""
    return torch.optim.Adam(params, lr=lr, betas=betas, fused=True)


def generator_state(generator: torch.Generator) -> tuple[str, torch.Tensor]:
    """A generator as (its device type, its state): what pickles in its place."""
    return generator.device.type, generator.get_state()


def restored_generator(saved: tuple[str, torch.Tensor], device: torch.device) -> torch.Generator:
    """A generator on ``device`` from :func:`generator_state`: the saved stream where it was saved on that
    device type, else (a run resumed on another device, whose generators draw differently) one seeded from
    the saved state."""
    kind, state = saved
    generator = torch.Generator(device=device)
    if kind == device.type:
        generator.set_state(state)
    else:
        generator.manual_seed(zlib.crc32(state.numpy().tobytes()))
    return generator


class OptimiserState:
    """Mixin of an object that owns ``self.optimizer`` (rebuilt with ``_new_optimizer()``) and
    ``self.generator``. It pickles with the optimiser's state_dict in its place (a checkpoint is read by
    torch's restricted unpickler: :mod:`..checkpoint_file`) and the generator's state; unpickled, it builds a
    new optimiser over its parameters, loads that state, and puts the generator on the run's device
    (:func:`~taichi_remix.backend.torch_device`, where the checkpoint's tensors are loaded), so that a run
    written on a GPU resumes on a CPU and the other way round."""

    optimizer: torch.optim.Optimizer
    generator: torch.Generator

    def _new_optimizer(self) -> torch.optim.Optimizer:
        raise NotImplementedError

    def __getstate__(self) -> dict:
        return {**vars(self), "optimizer": self.optimizer.state_dict(),
                "generator": generator_state(self.generator)}

    def __setstate__(self, state: dict) -> None:
        vars(self).update({k: v for k, v in state.items() if k not in ("optimizer", "generator")})
        self.generator = restored_generator(state["generator"], torch_device())
        self.optimizer = self._new_optimizer()
        self.optimizer.load_state_dict(state["optimizer"])
