"""LoRA adapters on the frozen backbone: their settings (rank, targets, the first adapted layer) as
peft configs, and a saved adapter made portable."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

LORA_TARGETS = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")


@dataclass(frozen=True)
class LoraSettings:
    r: int = 8
    alpha: int = 32
    dropout: float = 0.05
    targets: tuple[str, ...] = LORA_TARGETS
    first_layer: int = 0  # adapt layers first_layer.. only: backward then stops there (cheaper on a CPU)

    def peft_config(self, num_layers: int, random_init: bool = False):
        from peft import LoraConfig

        layers = list(range(self.first_layer, num_layers)) if self.first_layer else None
        return LoraConfig(r=self.r, lora_alpha=self.alpha, lora_dropout=self.dropout,
                          target_modules=list(self.targets), task_type="CAUSAL_LM",
                          layers_to_transform=layers, init_lora_weights=not random_init)

    @classmethod
    def from_peft(cls, cfg) -> LoraSettings:
        layers = cfg.layers_to_transform
        return cls(cfg.r, cfg.lora_alpha, cfg.lora_dropout, tuple(sorted(cfg.target_modules)),
                   min(layers) if layers else 0)

    def to_json(self) -> dict:
        return {**asdict(self), "targets": list(self.targets)}


def portable_adapter_config(adapter_dir: Path) -> None:
    """peft records the backbone's local directory in adapter_config.json; keep only its name, so a
    bundle names no path of the machine it was trained on (loading passes the backbone itself)."""
    path = Path(adapter_dir) / "adapter_config.json"
    cfg = json.loads(path.read_text())
    if cfg.get("base_model_name_or_path"):
        cfg["base_model_name_or_path"] = Path(cfg["base_model_name_or_path"]).name
    path.write_text(json.dumps(cfg, indent=2))
