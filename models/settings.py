"""What the models layer reads from the environment (FOREWARN_* variables); the service's Settings
extend this class, so each variable is declared once. Importable without torch."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

LM_DTYPES = ("auto", "float32", "bfloat16")


class ModelSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="FOREWARN_", extra="ignore")

    cache: Path = Field(default_factory=lambda: Path.home() / ".cache" / "forewarn",
                        description="where built-in LM backbones are kept once converted")
    lm_dtype: Literal[LM_DTYPES] = Field("auto", description="the LM's dtype when serving: auto is bfloat16 on CUDA "
                                         "and on CPUs with native bf16 (AMX, AVX-512 BF16), else float32")
    merge_narrator: bool = Field(True, description="fold the narrator LoRA into the LM's weights when serving, "
                                 "unless the verifier reads the bare backbone (a LoRA judge): 1.5x faster in bf16")
