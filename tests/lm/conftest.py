"""Fixtures for the latent-LM tests: a tiny random bundle (mechanics) and the real SmolLM2 backbone
(behaviour), each built once per session."""

from __future__ import annotations

import os

import pytest
import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")


@pytest.fixture(scope="session", autouse=True)
def _threads():
    torch.set_num_threads(min(2, torch.get_num_threads()))


@pytest.fixture(scope="session")
def tiny_bundle(tmp_path_factory):
    from models.bundle import make_tiny_bundle

    return make_tiny_bundle(tmp_path_factory.mktemp("bundle") / "tiny", seed=0)


@pytest.fixture(scope="session")
def tiny(tiny_bundle):
    """The tiny bundle, loaded: its .lm, .narrator and .verifier."""
    from models.bundle import Bundle

    return Bundle.load(tiny_bundle, device="cpu")


@pytest.fixture(scope="session")
def smollm2():
    """(model, tokenizer) of the real SmolLM2-135M-Instruct, converted from the package's GGUF."""
    from models.backbone import load_backbone

    return load_backbone(device="cpu")
