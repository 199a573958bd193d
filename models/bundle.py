"""Model bundle: one directory holding everything the service needs, checked on load
(docs/architecture.md, "The bundle").

    bundle.json              manifest: format, name, creation time, observation/action specs with
                             normalisation stats, world-model config, LM backbone reference, projector
                             and LoRA config, the verifier (a VerifierSpec), prompt templates, sha256 of
                             every file;
                             storage_dtype "float16" when halved (`forewarn bundle half`)
    world_model.safetensors  + world_model.json
    projector.safetensors    latent_dim -> LM hidden, per state; optionally the readout token's
                             outcome probe and class embeddings (models/projector.py)
    adapter/                 the narrator LoRA (a standard peft adapter directory)
    verifier_adapter/        the verifier LoRA (optional: the verifier may be the narrator, the bare
                             backbone, or an OpenAI-compatible endpoint)
    backbone/                optional: an HF model directory shipped inside the bundle (tiny test LMs)
    progress.json            optional: how far each readout class brings the task (training/progress.py),
                             for steering long tasks step by step

Only safetensors and JSON are read; nothing is unpickled. A bundle whose files changed, went missing,
or whose world model does not match the projector refuses to load, naming what is wrong."""

from __future__ import annotations

import hashlib
import json
import shutil
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from models.backbone import (
    DEFAULT_BACKBONE,
    default_device,
    ensure_builtin,
    load_backbone,
    serving_dtype,
    sha256_file,
)
from models.lm_runtime import LatentLM
from models.lora import portable_adapter_config
from models.narrator import Narrator
from models.settings import ModelSettings
from models.verifiers import Verifier, VerifierContext, VerifierSpec, VerifierSpecError, build_verifier
from models.verifiers.local import META_FILE, PROMPT_KEYS, TRAINED_CHOICE_METHOD, read_verifier_meta, trained_spec
from models.world_model import CONFIG_FILE, WEIGHTS_FILE, WorldModel, WorldModelConfig

FORMAT = "forewarn-bundle"
FORMAT_VERSION = 1
MANIFEST = "bundle.json"
PROJECTOR_FILE = "projector.safetensors"
ADAPTER_DIR = "adapter"
VERIFIER_DIR = "verifier_adapter"
BACKBONE_DIR = "backbone"
PROGRESS_FILE = "progress.json"


class BundleError(ValueError):
    """The bundle cannot be used; the message names the file or field at fault."""


def _hash_tree(root: Path) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): sha256_file(p)
            for p in sorted(root.rglob("*")) if p.is_file() and p.name != MANIFEST}


def _halve(path: Path) -> None:
    """Rewrite a safetensors file with its float32 tensors as float16."""
    with safe_open(str(path), "pt") as f:
        meta = f.metadata()
        state = {k: f.get_tensor(k) for k in f.keys()}
    save_file({k: v.half() if v.dtype == torch.float32 else v for k, v in state.items()}, str(path), metadata=meta)


def _same_tensors(a: Path, b: Path) -> bool:
    """Two safetensors files hold the same tensors (their bytes may differ in metadata)."""
    with safe_open(str(a), "pt") as fa, safe_open(str(b), "pt") as fb:
        return set(fa.keys()) == set(fb.keys()) and all(torch.equal(fa.get_tensor(k), fb.get_tensor(k))
                                                        for k in fa.keys())


def _scratch(out_dir: Path) -> Path:
    """The directory a bundle is assembled in before _seal moves it to out_dir (stale ones removed)."""
    tmp = out_dir.with_name(out_dir.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    return tmp


def _seal(tmp: Path, manifest: dict, out_dir: Path) -> Path:
    """Hash every file into the manifest, write it, and move the finished directory into place."""
    for config in tmp.rglob("adapter_config.json"):
        portable_adapter_config(config.parent)
    manifest["files"] = _hash_tree(tmp)
    manifest["id"] = hashlib.sha256(json.dumps(manifest["files"], sort_keys=True).encode()).hexdigest()[:12]
    (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2))
    if out_dir.exists():
        shutil.rmtree(out_dir)
    tmp.rename(out_dir)
    return out_dir


@dataclass
class Bundle:
    path: Path
    manifest: dict
    world_model: WorldModel
    lm: LatentLM
    narrator: Narrator
    verifier: Verifier
    verifier_spec: VerifierSpec  # the manifest's, with the load-time override applied
    progress: torch.Tensor | None = None  # [C] float32: each readout class's progress (progress.json), or None

    @property
    def bundle_id(self) -> str:
        return f"{self.manifest['name']}@{self.manifest['id']}"

    # ------------------------------------------------------------------ writing
    @staticmethod
    def write(out_dir: Path, world_model: WorldModel, lm: LatentLM, name: str, backbone: str,
              action_horizon: int = 64, verifier: VerifierSpec | None = None, extra: dict | None = None,
              backbone_dir: Path | None = None) -> Path:
        """Write a complete bundle atomically (a half-written bundle never appears under out_dir).
        `backbone` is the reference stored in the manifest; `backbone_dir` (optional) is copied in as
        backbone/ and referenced relatively. `verifier` defaults to the verifier adapter when `lm` has
        one, else the narrator."""
        out_dir = Path(out_dir)
        tmp = _scratch(out_dir)
        tmp.mkdir(parents=True)
        world_model.save(tmp)
        lm.save_projector(tmp / PROJECTOR_FILE)
        lm.save_adapter("narrator", tmp / ADAPTER_DIR)
        has_verifier = lm.has_adapter("verifier")
        if has_verifier:
            lm.save_adapter("verifier", tmp / VERIFIER_DIR)
        verifier = verifier or VerifierSpec("verifier" if has_verifier else "narrator")
        if verifier.kind == "verifier" and not has_verifier:
            raise BundleError("verifier.kind: 'verifier' needs a verifier adapter on the LM")
        if backbone_dir is not None:
            shutil.copytree(backbone_dir, tmp / BACKBONE_DIR)
            backbone = BACKBONE_DIR
        cfg, wm_meta = world_model.cfg, world_model.manifest()
        manifest = {
            "format": FORMAT, "format_version": FORMAT_VERSION, "name": name,
            "created": datetime.now(UTC).isoformat(timespec="seconds"),
            "observation": {"cameras": list(cfg.cameras), "image_size": cfg.image_size,
                            "proprio_dim": cfg.proprio_dim,
                            "proprio_normalization": wm_meta["normalization"]["proprio"]},
            "action": {"dim": cfg.action_dim, "horizon": action_horizon,
                       "normalization": wm_meta["normalization"]["action"]},
            "world_model": {"weights": WEIGHTS_FILE, "config_file": CONFIG_FILE, "config": cfg.to_json(),
                            "latent_dim": world_model.latent_dim},
            "lm": {"backbone": backbone, "hidden_size": lm.hidden, "n_latents": lm.n_latents,
                   "projector": {"file": PROJECTOR_FILE, "in_dim": lm.latent_dim, "out_dim": lm.hidden},
                   "lora": lm.lora.to_json(), "adapter": ADAPTER_DIR,
                   "verifier_adapter": VERIFIER_DIR if has_verifier else None,
                   "prompts": lm.prompts},
            "verifier": verifier.to_json(),
            **({"training": extra} if extra else {}),
        }
        return _seal(tmp, manifest, out_dir)

    @staticmethod
    def with_verifier(src: Path, verifier_dir: Path, out_dir: Path, choice_method: str = TRAINED_CHOICE_METHOD) -> Path:
        """A copy of bundle `src` whose verifier is the adapter in `verifier_dir` (training.train_verifier
        output). The verifier is trained once per backbone, independent of the task, so a better one
        upgrades existing bundles without retraining their narrators. It must have been trained with the
        bundle's prompts: the narrator shares the system prompt, and the verifier only answers well
        with the prompts it learnt."""
        src, verifier_dir, out_dir = Path(src), Path(verifier_dir), Path(out_dir)
        manifest = Bundle.read_manifest(src)
        try:
            meta = read_verifier_meta(verifier_dir)
        except FileNotFoundError as e:
            raise BundleError(str(e)) from None
        theirs, ours = meta.get("prompts") or {}, manifest["lm"].get("prompts") or {}
        if any(theirs.get(k) != ours.get(k) for k in PROMPT_KEYS):
            raise BundleError(f"{verifier_dir}: trained with other prompts than the bundle {src}'s")
        tmp = _scratch(out_dir)
        shutil.copytree(src, tmp, ignore=shutil.ignore_patterns(VERIFIER_DIR, MANIFEST))
        shutil.copytree(verifier_dir, tmp / VERIFIER_DIR, ignore=shutil.ignore_patterns(META_FILE))
        manifest["lm"]["verifier_adapter"] = VERIFIER_DIR
        manifest["verifier"] = trained_spec(meta, choice_method).to_json()
        manifest["created"] = datetime.now(UTC).isoformat(timespec="seconds")
        return _seal(tmp, manifest, out_dir)

    @staticmethod
    def with_narrator(src: Path, narrator_bundle: Path, out_dir: Path, world_model: bool = False) -> Path:
        """A copy of bundle `src` whose narrator (LoRA adapter and projector, and the training record)
        is that of `narrator_bundle` (`forewarn train-narrator` output), its verifiers kept. The narrator
        must have been trained on the same world model and backbone, with the same narration prompt;
        with `world_model` the narrator's world model (and its observation and action normalisation)
        replaces the bundle's instead: a re-trained world model and the narrator trained on it."""
        src, narrator_bundle, out_dir = Path(src), Path(narrator_bundle), Path(out_dir)
        ours, theirs = Bundle.read_manifest(src), Bundle.read_manifest(narrator_bundle)
        if not world_model and not _same_tensors(src / ours["world_model"]["weights"],
                                                 narrator_bundle / theirs["world_model"]["weights"]):
            raise BundleError(f"{narrator_bundle}: its narrator was trained on another world model than {src}'s "
                              "(replace both with --with-world-model)")
        for key in ("backbone", "n_latents"):
            if ours["lm"][key] != theirs["lm"][key]:
                raise BundleError(f"{narrator_bundle}: lm.{key} is {theirs['lm'][key]!r}, "
                                  f"{src} has {ours['lm'][key]!r}")
        for key in ("system", "narrate"):
            if (ours["lm"].get("prompts") or {}).get(key) != (theirs["lm"].get("prompts") or {}).get(key):
                raise BundleError(f"{narrator_bundle}: its narrator was trained with another {key!r} prompt")
        wm_files = (ours["world_model"]["weights"], ours["world_model"]["config_file"]) if world_model else ()
        tmp = _scratch(out_dir)
        shutil.copytree(src, tmp, ignore=shutil.ignore_patterns(ADAPTER_DIR, PROJECTOR_FILE, MANIFEST, *wm_files))
        shutil.copytree(narrator_bundle / theirs["lm"]["adapter"], tmp / ADAPTER_DIR)
        shutil.copy2(narrator_bundle / theirs["lm"]["projector"]["file"], tmp / PROJECTOR_FILE)
        manifest = {**ours, "created": datetime.now(UTC).isoformat(timespec="seconds"),
                    "lm": {**ours["lm"], "adapter": ADAPTER_DIR, "lora": theirs["lm"]["lora"],
                           "projector": {**theirs["lm"]["projector"], "file": PROJECTOR_FILE}}}
        if world_model:
            for name in (theirs["world_model"]["weights"], theirs["world_model"]["config_file"]):
                shutil.copy2(narrator_bundle / name, tmp / name)
            manifest.update({k: theirs[k] for k in ("world_model", "observation", "action")})
        if "training" in theirs:
            manifest["training"] = theirs["training"]
        return _seal(tmp, manifest, out_dir)

    @staticmethod
    def with_cross_encoder(src: Path, verifier_dir: Path, out_dir: Path, half: bool = True) -> Path:
        """A copy of bundle `src` whose verifier is the cross-encoder in `verifier_dir`
        (training.train_task_verifier output; text only, so any bundle takes it), its weights stored as
        float16 unless `half` is False (loading casts them back; bench/verifier_compare.py measures both).
        The LoRA verifier adapter stays in the bundle, selectable with a verifier override of kind
        "verifier"."""
        from models.verifiers.cross_encoder import BUNDLE_DIR, CONFIG_FILE, WEIGHTS_FILE

        src, verifier_dir, out_dir = Path(src), Path(verifier_dir), Path(out_dir)
        if not (verifier_dir / CONFIG_FILE).is_file():
            raise BundleError(f"{verifier_dir}: {CONFIG_FILE} missing (not a train-cross-encoder verifier)")
        manifest = Bundle.read_manifest(src)
        tmp = _scratch(out_dir)
        shutil.copytree(src, tmp, ignore=shutil.ignore_patterns(BUNDLE_DIR, MANIFEST))
        shutil.copytree(verifier_dir, tmp / BUNDLE_DIR)
        if half:
            _halve(tmp / BUNDLE_DIR / WEIGHTS_FILE)
        manifest["verifier"] = VerifierSpec("cross_encoder", "judge", options={"dir": BUNDLE_DIR}).to_json()
        manifest["created"] = datetime.now(UTC).isoformat(timespec="seconds")
        return _seal(tmp, manifest, out_dir)

    @staticmethod
    def with_progress(src: Path, table: Mapping, out_dir: Path) -> Path:
        """A copy of bundle `src` carrying `table` (training.progress.progress_table: one value per
        readout class) as progress.json."""
        src, out_dir = Path(src), Path(out_dir)
        manifest = Bundle.read_manifest(src)
        tmp = _scratch(out_dir)
        shutil.copytree(src, tmp, ignore=shutil.ignore_patterns(MANIFEST, PROGRESS_FILE))
        (tmp / PROGRESS_FILE).write_text(json.dumps(dict(table), indent=2))
        manifest["progress"] = PROGRESS_FILE
        return _seal(tmp, manifest, out_dir)

    @staticmethod
    def halved(src: Path, out_dir: Path) -> Path:
        """A copy of bundle `src` with every float32 tensor stored as float16: half the size on disk.
        Loading casts back to the model's dtype (float32 on a CPU), so only the storage rounding
        remains; `forewarn eval narration` on both copies shows what it costs."""
        src, out_dir = Path(src), Path(out_dir)
        manifest = Bundle.read_manifest(src)
        tmp = _scratch(out_dir)
        shutil.copytree(src, tmp, ignore=shutil.ignore_patterns(MANIFEST))
        for rel in manifest["files"]:
            if rel.endswith(".safetensors"):
                _halve(tmp / rel)
        manifest["storage_dtype"] = "float16"
        return _seal(tmp, manifest, out_dir)

    # ------------------------------------------------------------------ loading
    @staticmethod
    def read_manifest(path: Path) -> dict:
        """bundle.json after checking the format and every file's presence and sha256."""
        path = Path(path)
        mpath = path / MANIFEST
        if not mpath.is_file():
            raise BundleError(f"{path}: not a bundle ({MANIFEST} missing)")
        try:
            manifest = json.loads(mpath.read_text())
        except json.JSONDecodeError as e:
            raise BundleError(f"{mpath}: not valid JSON ({e})") from e
        if manifest.get("format") != FORMAT or manifest.get("format_version") != FORMAT_VERSION:
            raise BundleError(f"{mpath}: format {manifest.get('format')!r} version "
                              f"{manifest.get('format_version')!r}, expected {FORMAT!r} {FORMAT_VERSION}")
        for key in ("name", "files", "world_model", "lm", "verifier"):
            if key not in manifest:
                raise BundleError(f"{mpath}: field {key!r} missing")
        files = manifest["files"]
        for rel, digest in files.items():
            f = path / rel
            if not f.is_file():
                raise BundleError(f"{path}: file {rel} listed in {MANIFEST} is missing")
            if sha256_file(f) != digest:
                raise BundleError(f"{path}: file {rel} was changed (sha256 differs from {MANIFEST})")
        lm = manifest["lm"]
        required = [manifest["world_model"]["weights"], manifest["world_model"]["config_file"],
                    lm["projector"]["file"], f"{lm['adapter']}/adapter_config.json"]
        if lm.get("verifier_adapter"):
            required.append(f"{lm['verifier_adapter']}/adapter_config.json")
        for rel in required:
            if rel not in files:
                raise BundleError(f"{path}: required file {rel} is not in the bundle")
        return manifest

    @classmethod
    def load(cls, path: str | Path, device: str | torch.device | None = None, verifier: Mapping | None = None,
             merge: bool | None = False, cache: Path | None = None, lm_dtype: torch.dtype | None = None) -> Bundle:
        """Load and check a bundle. `verifier` (JSON, as in bundle.json) overrides the manifest's
        (VerifierSpec.overridden); `merge` folds the narrator LoRA into the backbone (only when the
        verifier does not need the unmodified backbone; None: whenever it does not); `cache` holds
        converted built-in backbones; `lm_dtype` is the LM's (default: load_backbone's)."""
        path = Path(path)
        device = torch.device(device) if device is not None else default_device()
        manifest = cls.read_manifest(path)
        wm_spec, lm_spec = manifest["world_model"], manifest["lm"]
        # dimensions first, from the files themselves: cheap, and a mismatch says exactly what is wrong
        wm_cfg = WorldModelConfig.from_json(json.loads((path / wm_spec["config_file"]).read_text())["config"])
        with safe_open(str(path / lm_spec["projector"]["file"]), "pt") as f:
            if "weight" not in f.keys():
                raise BundleError(f"{path}: {lm_spec['projector']['file']} holds no 'weight' tensor")
            out_dim, in_dim = f.get_slice("weight").get_shape()
        if in_dim != wm_cfg.latent_dim:
            raise BundleError(f"{path}: the world model's latent_dim is {wm_cfg.latent_dim} but the projector "
                              f"takes {in_dim}-dim latents; they were not trained together")
        world_model = WorldModel.from_files(path / wm_spec["weights"], path / wm_spec["config_file"], device)
        model, tokenizer = load_backbone(lm_spec["backbone"], device, base_dir=path, cache=cache, dtype=lm_dtype)
        hidden = model.get_input_embeddings().embedding_dim
        if out_dim != hidden:
            raise BundleError(f"{path}: the projector writes {out_dim}-dim embeddings but the backbone "
                              f"{lm_spec['backbone']!r} has hidden size {hidden}")
        lm = LatentLM.load(model, tokenizer, in_dim, path / lm_spec["adapter"], path / lm_spec["projector"]["file"],
                           n_latents=lm_spec.get("n_latents", 16), prompts=lm_spec.get("prompts"))
        spec = VerifierSpec.from_json(manifest["verifier"]).overridden(verifier)
        try:
            chosen = build_verifier(spec, VerifierContext(lm, path, manifest))
        except VerifierSpecError as e:
            raise BundleError(str(e)) from None
        if merge is None:
            merge = not chosen.reads_backbone
        if merge:
            if chosen.reads_backbone:
                raise BundleError(f"verifier: cannot merge the narrator while the verifier is {spec.kind!r}")
            lm.merge()
        return cls(path, manifest, world_model, lm, Narrator(lm), chosen, spec, _progress(path, manifest, lm))

    @classmethod
    def load_for_serving(cls, path: str | Path, device: str | torch.device | None = None,
                         settings: ModelSettings | None = None, **kwargs) -> Bundle:
        """Load as `forewarn serve` does: the LM in settings.lm_dtype (auto: bf16 where it is native),
        the narrator merged into it when settings.merge_narrator and the verifier allows."""
        settings = settings or ModelSettings()
        device = torch.device(device) if device is not None else default_device()
        return cls.load(path, device, lm_dtype=serving_dtype(settings.lm_dtype, device),
                        merge=None if settings.merge_narrator else False, cache=settings.cache, **kwargs)


def _progress(path: Path, manifest: dict, lm: LatentLM) -> torch.Tensor | None:
    """The bundle's progress table as [C] float32, checked against the readout it is for."""
    name = manifest.get("progress")
    if name is None:
        return None
    if name not in manifest["files"]:
        raise BundleError(f"{path}: progress file {name} is not in the bundle")
    try:
        table = json.loads((path / name).read_text())
        values = [float(v) for v in table["progress"]]
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise BundleError(f"{path}: {name} is not a progress table ({e})") from None
    if len(values) != lm.projector.n_classes or not all(0.0 <= v <= 1.0 for v in values):
        raise BundleError(f"{path}: {name} holds {len(values)} progress values in [0, 1]; the readout has "
                          f"{lm.projector.n_classes} classes")
    trained = ((manifest.get("training") or {}).get("readout_probe") or {}).get("classes")
    if trained is not None and table.get("classes") != trained:
        raise BundleError(f"{path}: {name} is for other readout classes than the narrator's")
    return torch.tensor(values, dtype=torch.float32)


def tiny_backbone(out_dir: Path, seed: int = 0, hidden: int = 64, layers: int = 2) -> Path:
    """A randomly initialised tiny Llama with SmolLM2's real tokenizer and chat template."""
    from transformers import AutoTokenizer, LlamaConfig, LlamaForCausalLM

    tokenizer = AutoTokenizer.from_pretrained(ensure_builtin(DEFAULT_BACKBONE))
    cfg = LlamaConfig(vocab_size=len(tokenizer), hidden_size=hidden, intermediate_size=2 * hidden,
                      num_hidden_layers=layers, num_attention_heads=4, num_key_value_heads=2,
                      max_position_embeddings=2048, tie_word_embeddings=True,
                      bos_token_id=tokenizer.bos_token_id, eos_token_id=tokenizer.eos_token_id,
                      pad_token_id=tokenizer.pad_token_id)
    torch.manual_seed(seed)
    LlamaForCausalLM(cfg).save_pretrained(out_dir)
    tokenizer.save_pretrained(out_dir)
    return Path(out_dir)


def make_tiny_bundle(out_dir: str | Path, seed: int = 0, action_horizon: int = 64) -> Path:
    """A complete valid bundle with a tiny random world model and a tiny random Llama LM (real SmolLM2
    tokenizer), both adapters randomly initialised so that they change the logits: for fast tests
    (`action_horizon`: the steps of a plan it takes)."""
    out_dir = Path(out_dir)
    torch.manual_seed(seed)
    world_model = WorldModel(WorldModelConfig.preset("tiny")).eval()
    scratch = out_dir.with_name(out_dir.name + ".backbone")
    shutil.rmtree(scratch, ignore_errors=True)
    tiny_backbone(scratch, seed)
    model, tokenizer = load_backbone(str(scratch), "cpu")
    torch.manual_seed(seed)
    lm = LatentLM.create(model, tokenizer, world_model.latent_dim, random_init=True)
    Bundle.write(out_dir, world_model, lm, name=f"tiny-{seed}", backbone=BACKBONE_DIR, backbone_dir=scratch,
                 action_horizon=action_horizon, extra={"note": "random weights, for tests"})
    shutil.rmtree(scratch, ignore_errors=True)
    return out_dir
