"""GSE as a PEFT method: ``PeftModel.from_pretrained(model, gse_dir)``.

After ``gse_torch.register_peft()`` (called by ``import gse_torch`` when peft is
installed), a gse adapter directory whose ``adapter_config.json`` carries
``"peft_type": "GSE_TORCH"`` loads through PEFT's ordinary entry point. The layers are
built by :func:`gse_torch.load_adapter` (``W̃0`` from ``base/``, factors from
``adapter_model.safetensors``); PEFT's own state-dict pass then maps the file's keys
``P.gse.*`` onto ``base_model.model.P.gse.*`` and sets the same values again.

peft 0.22's ``register_peft_method`` only accepts names that are members of the
``PeftType`` enum, and ``GSE_TORCH`` is not one, so this module adds the member to the
enum first (Python's enum has no public way to do that: ``_add_member_`` where the
interpreter has it, else the member maps directly). Only local directories are
supported (the loader needs ``base/``). Saving goes through
:func:`gse_torch.save_adapter`, not ``PeftModel.save_pretrained``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

from .format import PEFT_TYPE

PREFIX = "gse."


def _add_peft_type():
    from peft.utils.peft_types import PeftType

    if PEFT_TYPE in PeftType.__members__:
        return PeftType[PEFT_TYPE]
    member = str.__new__(PeftType, PEFT_TYPE)
    member._name_ = PEFT_TYPE
    member._value_ = PEFT_TYPE
    if hasattr(PeftType, "_add_member_"):  # Python ≥ 3.13
        PeftType._add_member_(PEFT_TYPE, member)
    else:
        member.__objclass__ = PeftType
        member._sort_order_ = len(PeftType._member_names_)
        PeftType._member_map_[PEFT_TYPE] = member
        PeftType._member_names_.append(PEFT_TYPE)
        type.__setattr__(PeftType, PEFT_TYPE, member)
    PeftType._value2member_map_[PEFT_TYPE] = member
    return member


def _classes():
    from peft.config import PeftConfig
    from peft.tuners.tuners_utils import BaseTuner

    peft_type = _add_peft_type()

    @dataclass
    class GSEConfig(PeftConfig):
        """``adapter_config.json`` of a gse adapter, as PEFT sees it. The gse fields
        are kept for reference; :func:`gse_torch.load_adapter` re-reads and checks the
        file itself."""

        format: str = "gse"
        format_version: int = 1
        gse_version: Optional[str] = None
        convention: Optional[str] = None
        init: Optional[str] = None
        rank: Optional[int] = None
        num_experts: Optional[int] = None
        num_generalized_experts: Optional[int] = None
        num_specialized_experts: Optional[int] = None
        generalized_rank: Optional[int] = None
        specialized_rank: Optional[int] = None
        top_k: Optional[int] = None
        s_g: Optional[float] = None
        s_base: Optional[float] = None
        specialized_scaling: Optional[str] = None
        router_std: Optional[float] = None
        router_init: Optional[str] = None
        adapter_dtype: Optional[str] = None
        base_dtype: Optional[str] = None
        svd: Optional[dict] = None
        seed: Optional[int] = None
        base_model: Optional[str] = None
        target_modules: list = field(default_factory=list)
        rho: Optional[float] = None
        eta: Optional[float] = None
        init_cof: Optional[float] = None
        at_init: bool = True
        lora_dropout: float = 0.0
        gse_dir: Optional[str] = field(default=None, metadata={"help": "the directory it was read from"})

        def __post_init__(self):
            super().__post_init__()
            self.peft_type = peft_type

        @classmethod
        def from_pretrained(cls, pretrained_model_name_or_path, subfolder=None, **kwargs):
            import os

            path = os.path.join(pretrained_model_name_or_path, subfolder) if subfolder else pretrained_model_name_or_path
            if not os.path.isdir(path):
                raise ValueError(f"`{path}`: a gse adapter must be a local directory (its `base/` holds W̃0)")
            from .format import read_config

            read_config(path)  # format / version check, with gse's message
            config = super().from_pretrained(pretrained_model_name_or_path, subfolder=subfolder, **kwargs)
            config.gse_dir = path
            return config

    class GSEModel(BaseTuner):
        """The PEFT tuner of GSE: injection is :func:`gse_torch.load_adapter`."""

        prefix: str = PREFIX
        tuner_layer_cls = ()

        def inject_adapter(self, model, adapter_name, autocast_adapter_dtype=True, low_cpu_mem_usage=False,
                           state_dict=None, **kwargs: Any):
            from .adapter import load_adapter

            config = self.peft_config[adapter_name]
            if config.gse_dir is None:
                raise ValueError("a GSE config needs `gse_dir` (use PeftModel.from_pretrained on a gse directory)")
            if len(self.peft_config) > 1:
                raise ValueError("gse_torch supports one GSE adapter per model")
            load_adapter(model, config.gse_dir, dropout=config.lora_dropout)
            self.targeted_module_names = list(model._gse_adapter["modules"].values())
            if config.inference_mode:
                for n, p in model.named_parameters():
                    p.requires_grad_(False)

        def _create_and_replace(self, *args, **kwargs):  # injection is inject_adapter's
            raise NotImplementedError

        @staticmethod
        def _check_target_module_exists(peft_config, key):
            return key in (peft_config.target_modules or [])

        def _mark_only_adapters_as_trainable(self, model) -> None:
            from .adapter import _mark_trainable

            _mark_trainable(model)

        def _prepare_adapter_config(self, peft_config, model_config):
            return peft_config

        def set_requires_grad(self, adapter_names, requires_grad: bool = True) -> None:
            from .layer import gse_layers

            for _, layer in gse_layers(self.model):
                for n, p in layer.gse.named_parameters():
                    p.requires_grad_(requires_grad)

        def _cast_adapter_dtype(self, adapter_name, autocast_adapter_dtype=True) -> None:
            return None  # the stored dtypes are the format's

        @classmethod
        def _remap_adapter_state_dict_for_load(cls, model, config, adapter_name, state_dict):
            prefix = "base_model.model."
            wrapped = any(n.startswith(prefix) for n, _ in model.named_parameters())
            return {(prefix + k if wrapped else k): v for k, v in state_dict.items()}

    return GSEConfig, GSEModel


_REGISTERED = None


def register_peft():
    """Register GSE with peft (idempotent); returns ``(GSEConfig, GSEModel)``."""
    global _REGISTERED
    if _REGISTERED is not None:
        return _REGISTERED
    from peft.mapping import PEFT_TYPE_TO_CONFIG_MAPPING
    from peft.utils.peft_types import register_peft_method

    config_cls, model_cls = _classes()
    if PEFT_TYPE not in PEFT_TYPE_TO_CONFIG_MAPPING:
        register_peft_method(name=PEFT_TYPE.lower(), config_cls=config_cls, model_cls=model_cls, prefix=PREFIX)
    _REGISTERED = (config_cls, model_cls)
    return _REGISTERED
