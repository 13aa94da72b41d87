"""The RRO loop's parts one by one: the mixing schedule is a pure function of (seed, step, pool size), the telemetry
sink writes strict JSON, and the dualdiff3d method (also from a config.yml written before the RRO pipeline existed)
builds the RRO pipeline, which does the model-and-optimizer surgery and adds an "alongside" pseudo-view's loss to its
iteration's real view."""

from __future__ import annotations

import json

import torch
from nerfstudio.pipelines.base_pipeline import VanillaPipelineConfig

from dualdiff3d_ns.method_configs import build_trainer_config
from dualdiff3d_ns.rro.pipeline import RROPipeline, RROPipelineConfig, SceneSurgery
from dualdiff3d_ns.rro.rollback import RollbackCache
from dualdiff3d_ns.rro.schedule import MixingSchedule
from dualdiff3d_ns.rro.telemetry import Telemetry


def test_the_mixing_schedule_depends_only_on_seed_step_and_pool_size():
    a, b, other = MixingSchedule(0.6, seed=4), MixingSchedule(0.6, seed=4), MixingSchedule(0.6, seed=5)
    assert [a.pseudo_view_index(s, 3) for s in range(20)] == [None] * 20  # inactive until a round fills the pool
    for m in (a, b, other):
        m.load_state_dict({"pseudo_active": True})
    picks = [a.pseudo_view_index(s, 3) for s in range(300)]
    assert picks == [b.pseudo_view_index(s, 3) for s in reversed(range(300))][::-1]  # any order of asking
    assert picks != [other.pseudo_view_index(s, 3) for s in range(300)]
    assert sum(p is not None for p in picks) == 120 and a.state_dict() == {"pseudo_active": True}


def test_telemetry_writes_strict_json_and_nothing_without_a_folder(tmp_path):
    Telemetry().event("validation", score=float("nan"))  # no log file: nothing to write, no error
    sink = Telemetry(log_path=tmp_path / "run" / "rro_log.jsonl")
    sink.event("validation", step=3, lpips=float("nan"), score=1.5)
    sink.event("rollback", step=4)
    lines = [json.loads(line) for line in sink.log_path.read_text().splitlines()]
    assert lines == [{"event": "validation", "step": 3, "lpips": None, "score": 1.5}, {"event": "rollback", "step": 4}]


def test_dualdiff3d_builds_the_rro_pipeline_also_from_an_old_config():
    config = build_trainer_config("dualdiff3d")
    assert isinstance(config.pipeline, RROPipelineConfig) and config.pipeline._target is RROPipeline
    assert type(build_trainer_config("dualdiff3d-plain").pipeline) is VanillaPipelineConfig
    old = VanillaPipelineConfig(datamanager=config.pipeline.datamanager, model=config.pipeline.model)
    upgraded = RROPipelineConfig.of(old)
    assert upgraded._target is RROPipeline and upgraded.datamanager is old.datamanager and upgraded.model is old.model


class _RenderingModel(torch.nn.Module):
    """Renders a camera (a number here) and keeps the rasterization info of its last render, as the 3DGS model does."""

    def __init__(self):
        super().__init__()
        self.renders = []

    def forward(self, camera):
        self.renders.append(camera)
        self.info = {"camera": camera}
        return {"rgb": torch.tensor(float(camera))}

    def get_metrics_dict(self, outputs, batch):
        return {}

    def get_loss_dict(self, outputs, batch, metrics_dict=None):
        return {"pseudo_l1": outputs["rgb"]} if "confidence_mask" in batch else {"main_loss": outputs["rgb"]}


class _Datamanager:
    """Real view 1 at every step; pseudo-view 7 beside it at odd steps (rro.mixing "alongside")."""

    rro_loop = object()

    def next_train(self, step):
        return 1, {"image": None}

    def next_pseudo_view(self, step):
        return (7, {"confidence_mask": None}) if step % 2 else None


def test_an_alongside_pseudo_view_adds_its_loss_to_the_real_views_and_leaves_densification_the_real_views():
    pipeline = RROPipeline.__new__(RROPipeline)
    torch.nn.Module.__init__(pipeline)
    pipeline.datamanager, pipeline._model, pipeline.world_size = _Datamanager(), _RenderingModel(), 1
    _, plain_step, _ = pipeline.get_train_loss_dict(0)
    assert plain_step == {"main_loss": torch.tensor(1.0)} and pipeline.model.renders == [1]
    _, both, _ = pipeline.get_train_loss_dict(1)
    assert both == {"main_loss": torch.tensor(1.0), "pseudo_l1": torch.tensor(7.0)}
    assert pipeline.model.renders == [1, 1, 7]
    assert pipeline.model.info == {"camera": 1}  # what the strategy's post-backward step reads: the real view's


class _Model:
    """Two Gaussians' attributes, their optimizers and a strategy state: what the surgery touches."""

    def __init__(self):
        self.gauss_params = torch.nn.ParameterDict({"means": torch.nn.Parameter(torch.zeros(2, 3))})
        self.strategy_state = {"grad2d": torch.zeros(2)}
        self.optimizers = {"means": torch.optim.Adam([self.gauss_params["means"]], lr=0.1)}


def test_scene_surgery_restores_a_snapshot_into_new_parameters_the_optimizers_follow():
    model = _Model()
    surgery, cache = SceneSurgery(model, model.optimizers), RollbackCache()
    surgery.snapshot(cache, step=5, round_idx=0)
    model.gauss_params["means"] = torch.nn.Parameter(torch.ones(3, 3))  # densified: a new Parameter ...
    assert surgery.rebind_optimizers() == 1  # ... that the optimizer follows once re-pointed
    surgery.restore(cache)
    means = model.gauss_params["means"]
    assert torch.equal(means.detach(), torch.zeros(2, 3)) and model.optimizers["means"].param_groups[0]["params"] == [means]
