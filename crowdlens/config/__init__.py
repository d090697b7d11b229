"""Every configuration of crowdlens: frozen dataclasses, the one source of defaults.

* ``crowdlens.config.sim`` — the simulator (``SimConfig``, the humans' ``OrcaParams``, the
  robot's ``SocialForceParams``) and its presets;
* ``crowdlens.config.data`` — dataset generation (``GenerateConfig``);
* ``crowdlens.config.train`` — CQL, flow and LDM hyperparameters and ``TrainSettings``;
* ``crowdlens.config.eval`` — evaluation and ``simulate`` runs (a method's own parameters live
  on its spec, ``crowdlens.eval.methods``);
* ``crowdlens.config.pipeline`` — ``reproduce`` / ``quickstart``;
* ``crowdlens.config.backend`` — where the tasks of a run execute (``Backend``: local or Ray).

Serialization (``to_dict``, ``from_dict``, ``config_hash``) and the one override helper
(``override``, fed by the CLI's flags and ``--set``) are in ``crowdlens.config.core``. Nothing
here imports torch, numpy or the simulator.
"""

from crowdlens.config.backend import BACKEND_KINDS, SWEEP_LOCAL_WORKERS, Backend, BackendKind
from crowdlens.config.core import (
    CONFIG_SCHEMA_VERSION,
    config_hash,
    default,
    from_dict,
    override,
    parse_assignments,
    to_dict,
    to_json,
)
from crowdlens.config.data import DEFAULT_OBSERVATION, EXPERTS, GENERATE_BATCH_SIZE, GENERATE_WORKERS, Expert, GenerateConfig
from crowdlens.config.eval import (
    CALIBRATION_SEED,
    DEFAULT_EVAL_SEED,
    RECORD_MODES,
    SWEEP_METHODS,
    CalibrateConfig,
    DetectorConfig,
    EvalConfig,
    RecordMode,
    SimulateConfig,
)
from crowdlens.config.pipeline import PROTOCOLS, RUN_DIRECTORIES, PipelineConfig, quickstart_config
from crowdlens.config.sim import (
    DEFAULT_PRESET,
    PRESETS,
    SCENARIOS,
    OrcaParams,
    Scenario,
    SimConfig,
    SocialForceParams,
    is_scenario,
    sim_config,
    sim_differences,
)
from crowdlens.config.train import ENCODER_KINDS, CQLConfig, EncoderKind, FlowConfig, LDMConfig, TrainSettings

__all__ = [
    "BACKEND_KINDS",
    "CALIBRATION_SEED",
    "CONFIG_SCHEMA_VERSION",
    "DEFAULT_EVAL_SEED",
    "DEFAULT_OBSERVATION",
    "DEFAULT_PRESET",
    "ENCODER_KINDS",
    "EXPERTS",
    "GENERATE_BATCH_SIZE",
    "GENERATE_WORKERS",
    "PRESETS",
    "PROTOCOLS",
    "RECORD_MODES",
    "RUN_DIRECTORIES",
    "SCENARIOS",
    "SWEEP_LOCAL_WORKERS",
    "SWEEP_METHODS",
    "Backend",
    "BackendKind",
    "CQLConfig",
    "CalibrateConfig",
    "DetectorConfig",
    "EncoderKind",
    "EvalConfig",
    "Expert",
    "FlowConfig",
    "GenerateConfig",
    "LDMConfig",
    "OrcaParams",
    "PipelineConfig",
    "RecordMode",
    "Scenario",
    "SimConfig",
    "SimulateConfig",
    "SocialForceParams",
    "TrainSettings",
    "config_hash",
    "default",
    "from_dict",
    "is_scenario",
    "override",
    "parse_assignments",
    "quickstart_config",
    "sim_config",
    "sim_differences",
    "to_dict",
    "to_json",
]
