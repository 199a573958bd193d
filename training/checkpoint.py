"""Training checkpoints as safetensors + JSON (model, optimizer moments, step): resumable without
pickles, so a checkpoint from anywhere can be opened safely."""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file


def save_checkpoint(directory: Path, model: torch.nn.Module, optimizer: torch.optim.Optimizer,
                    meta: dict) -> None:
    """Write atomically: a crash mid-write leaves the previous checkpoint intact."""
    tmp = directory.with_name(directory.name + ".tmp")
    tmp.mkdir(parents=True, exist_ok=True)
    save_file({k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}, tmp / "model.safetensors")
    opt = optimizer.state_dict()
    tensors, scalars = {}, {}
    for idx, slots in opt["state"].items():
        for name, value in slots.items():
            if torch.is_tensor(value) and value.dim() > 0:
                tensors[f"{idx}.{name}"] = value.detach().cpu().contiguous()
            else:
                scalars[f"{idx}.{name}"] = float(value)
    save_file(tensors, tmp / "optimizer.safetensors")
    (tmp / "state.json").write_text(json.dumps(
        {"meta": meta, "optimizer": {"param_groups": opt["param_groups"], "scalars": scalars}}, indent=2))
    if directory.exists():
        old = directory.with_name(directory.name + ".old")
        os.replace(directory, old)
        os.replace(tmp, directory)
        for f in old.iterdir():
            f.unlink()
        old.rmdir()
    else:
        os.replace(tmp, directory)


def load_checkpoint(directory: Path, model: torch.nn.Module, optimizer: torch.optim.Optimizer) -> dict:
    """Restore model and optimizer in place; returns the saved meta (step, config, ...)."""
    model.load_state_dict(load_file(str(directory / "model.safetensors")))
    state = json.loads((directory / "state.json").read_text())
    tensors = load_file(str(directory / "optimizer.safetensors"))
    slots: dict[int, dict] = {}
    for key, value in tensors.items():
        idx, name = key.split(".", 1)
        slots.setdefault(int(idx), {})[name] = value
    for key, value in state["optimizer"]["scalars"].items():
        idx, name = key.split(".", 1)
        slots.setdefault(int(idx), {})[name] = torch.tensor(value)
    optimizer.load_state_dict({"state": slots, "param_groups": state["optimizer"]["param_groups"]})
    return state["meta"]


class Trainable(torch.nn.Module):
    """The trainable tensors of a model, for checkpoints (the frozen ones come from their files)."""

    def __init__(self, model: torch.nn.Module):
        super().__init__()
        self.params = {k: v for k, v in model.named_parameters() if v.requires_grad}

    def state_dict(self, *args, **kwargs):
        return {k: v.detach() for k, v in self.params.items()}

    def load_state_dict(self, state, strict: bool = True):
        if set(state) != set(self.params):
            raise ValueError(f"checkpoint: {len(set(state) ^ set(self.params))} tensor names differ from the model's")
        with torch.no_grad():
            for k, v in state.items():
                self.params[k].copy_(v)


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def stop_on_sigterm() -> None:
    """A background job ignores Ctrl-C's SIGINT; `kill` (SIGTERM) then stops it as cleanly."""
    signal.signal(signal.SIGTERM, _interrupt)
