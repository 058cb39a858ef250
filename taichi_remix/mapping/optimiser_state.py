"""Pickling a step's owner with its optimiser as a state_dict, so that checkpoints hold no optimiser object."""

import torch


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
