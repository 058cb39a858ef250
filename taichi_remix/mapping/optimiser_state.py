"""The optimiser of mapping and BA steps, and pickling a step's owner with its optimiser as a state_dict, so
that checkpoints hold no optimiser object."""

from collections.abc import Iterable

import torch


def adam(params: Iterable[torch.nn.Parameter], lr: float, betas: tuple[float, float]) -> torch.optim.Adam:
    """Adam updating each parameter tensor in one fused kernel (torch's ``fused=True``): over the hash
    table (16 x 2^16 x 2 floats) a step took 6.5 ms in the per-operation form and 0.8 ms fused, on 2 CPU
    threads; a lite mapping step is about 110 ms."""
    return torch.optim.Adam(params, lr=lr, betas=betas, fused=True)


class OptimiserState:
    """Mixin of an object that owns ``self.optimizer`` and rebuilds it with ``_new_optimizer()``: it pickles
    with the optimiser's state_dict in its place and, unpickled, builds a new optimiser over its parameters
    and loads that state (a checkpoint is read by torch's restricted unpickler: :mod:`..checkpoint_file`)."""

    optimizer: torch.optim.Optimizer

    def _new_optimizer(self) -> torch.optim.Optimizer:
        raise NotImplementedError

    def __getstate__(self) -> dict:
        return {**vars(self), "optimizer": self.optimizer.state_dict()}

    def __setstate__(self, state: dict) -> None:
        vars(self).update({k: v for k, v in state.items() if k != "optimizer"})
        self.optimizer = self._new_optimizer()
        self.optimizer.load_state_dict(state["optimizer"])
