"""KEPP (Nagasinghe et al., 2024) as its code has it: a step model, a knowledge graph, a plan model.

Two stages of one run: ``step`` (PDPP's engine without the task block, predicting a_1 and a_T),
then ``plan`` (PDPP's engine with the task block replaced by the [PKG | LLM] blocks of the two
most probable graph walks from the predicted ends), trained on the paths retrieved from the step
model's EMA predictions on the train windows. The graph is the store's ``transitions`` table,
kept as a buffer. Under the GT-ends protocol the ground-truth ends replace the plan's ends after
prediction and never reach the retrieval. How each part follows KEPP's ``step/``, ``PKG/`` and
``plan/``: docs/planners/kepp.md.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import TYPE_CHECKING, Any

import torch
from torch import nn

from clad.config import DataDims, RunConfig, SamplerSpec
from clad.diffusion.engine import LossOutput, denoise, noised, weighted_loss
from clad.diffusion.layout import PlanLayout
from clad.diffusion.schedule import NoiseSchedule
from clad.diffusion.seeds import Generators, expand, randn
from clad.diffusion.unet import TemporalUNet
from clad.planners.base import (
    Conditions,
    Planner,
    PlanSample,
    Stage,
    StageLoss,
    TrainWindows,
    format_count,
    parameter_count,
)
from clad.planners.kepp.graph import KnowledgeGraph, Walk, kepp_paths
from clad.planners.kepp.options import Model as ModelConfig
from clad.planners.kepp.options import Train as TrainConfig

if TYPE_CHECKING:
    from clad.data.splits import TrainSplits
    from clad.data.windows import Batch

PATH_WEIGHTS = (2 / 3, 1 / 3)  # KEPP's soft multi-hot of its two retrieved paths


def path_blocks(paths: torch.Tensor, n_actions: int) -> torch.Tensor:
    """The [PKG | LLM] rows of two paths: paths [B, 2, T] int64 -> [B, T, 2A] float32.

    Path 2's weight is written after path 1's, so where they agree the entry is 1/3 (KEPP's
    ``one_hot.py`` assigns, it does not add). Both blocks hold the same paths.
    """
    batch, _, horizon = paths.shape
    block = torch.zeros(batch, horizon, n_actions, device=paths.device)
    for which, weight in enumerate(PATH_WEIGHTS):
        block.scatter_(-1, paths[:, which, :, None], weight)
    return torch.cat([block, block], dim=-1)


class Engine(nn.Module):
    """PDPP's x0-predicting diffusion over a plan layout; subclasses say how it is projected."""

    loss_weights: torch.Tensor  # [T, W] a buffer

    def __init__(self, layout: PlanLayout, cfg: ModelConfig, weights: torch.Tensor):
        super().__init__()
        self.layout, self.cfg, self.horizon = layout, cfg, int(weights.shape[0])
        self.unet = TemporalUNet(layout.width, cfg.unet)
        self.schedule = NoiseSchedule(cfg.diffusion.n_steps, cfg.diffusion.cosine_s)
        self.register_buffer("loss_weights", weights, persistent=False)

    def project(self, x: torch.Tensor, condition: torch.Tensor) -> torch.Tensor:
        """x [B, T, W], condition [B, T, C + O] -> [B, T, W] with the fixed blocks written."""
        return self.layout.project(x, condition)

    def loss(self, x0: torch.Tensor, condition: torch.Tensor) -> LossOutput:
        """Weighted squared error of the projected x0 prediction: x0 [B, T, W] (projected)."""
        t = torch.randint(0, self.schedule.n_steps, (x0.shape[0],), device=x0.device)
        x_t = self.projected_actions(noised(self.schedule, x0, t, condition, self.layout))
        pred = self.projected_actions(self.unet(x_t, t, channels=self.layout.action))
        return weighted_loss(pred, x0, self.loss_weights, self.layout)

    def projected_actions(self, x: torch.Tensor) -> torch.Tensor:
        """A plan or its action block [B, T, N] as ``project`` leaves its rows: untouched."""
        return x

    def denoise(
        self, condition: torch.Tensor, sampler: SamplerSpec, generator: Generators
    ) -> torch.Tensor:
        """A plan [B, T, W] from pure noise, projected after every step; condition [B, T, C+O]
        (with a ``SeedBatch``, every seed's rows: [S·B, T, C+O])."""
        shape = (condition.shape[0], condition.shape[1], self.layout.width)
        x = randn(shape, generator, condition.device, condition.dtype)
        spacing = self.cfg.diffusion.ddim_spacing
        timesteps = self.schedule.timesteps(sampler.kind, sampler.steps, spacing)
        project = partial(self.project, condition=condition)
        return denoise(x, self.schedule, timesteps, self.unet, project, sampler.kind, generator)


class StepModel(Engine):
    """KEPP's step model: x = [A | O]; only the first and last rows are ever nonzero."""

    def __init__(self, cfg: ModelConfig, dims: DataDims):
        layout = PlanLayout(0, dims.n_actions, dims.obs_dim)
        weights = layout.action_weights(dims.horizon, cfg.diffusion.end_action_weight)
        weights[1:-1, layout.action] = 0.0  # the middle rows' actions are not learnt
        super().__init__(layout, cfg, weights)

    def condition(self, obs: torch.Tensor) -> torch.Tensor:
        """obs [B, 2, O] -> [B, T, O]: o_s, o_g on the end rows (there is no task block)."""
        rows = obs.new_zeros(obs.shape[0], self.horizon, 0)
        return self.layout.condition_rows(obs, rows)

    def project(self, x: torch.Tensor, condition: torch.Tensor) -> torch.Tensor:
        """Write o_s, o_g and zero every middle row, actions included."""
        return _end_rows(self.layout.project(x, condition))

    def projected_actions(self, x: torch.Tensor) -> torch.Tensor:
        """A plan or its action block [B, T, N] with its middle rows zeroed, as ``project``."""
        return _end_rows(x)

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> LossOutput:
        """The training loss. obs [B, 2, O], actions [B, T] (the middle ones are zeroed)."""
        condition = self.condition(obs)
        return self.loss(
            self.project(self.layout.with_actions(condition, actions), condition), condition
        )

    @torch.no_grad()
    def predict_ends(
        self, obs: torch.Tensor, sampler: SamplerSpec, generator: Generators
    ) -> torch.Tensor:
        """The predicted (a_1, a_T): obs [B, 2, O] -> [B, 2] int64 ([S·B, 2] for a SeedBatch)."""
        condition = expand(generator, self.condition(obs))
        scores = self.layout.action_scores(self.denoise(condition, sampler, generator))
        return scores[:, [0, -1]].float().argmax(dim=-1)


class PlanModel(Engine):
    """KEPP's plan model: x = [PKG A | LLM A | actions A | O], the path blocks projected."""

    def __init__(self, cfg: ModelConfig, dims: DataDims):
        layout = PlanLayout(2 * dims.n_actions, dims.n_actions, dims.obs_dim)
        weights = layout.action_weights(dims.horizon, cfg.kepp.plan_end_weight)
        super().__init__(layout, cfg, weights)

    def condition(self, obs: torch.Tensor, paths: torch.Tensor) -> torch.Tensor:
        """obs [B, 2, O], paths [B, 2, T] int64 -> [B, T, 2A + O]."""
        return self.layout.condition_rows(obs, path_blocks(paths, self.layout.n_actions))

    def forward(self, obs: torch.Tensor, paths: torch.Tensor, actions: torch.Tensor) -> LossOutput:
        """The training loss. obs [B, 2, O], paths [B, 2, T], actions [B, T]."""
        condition = self.condition(obs, paths)
        return self.loss(self.layout.with_actions(condition, actions), condition)

    @torch.no_grad()
    def sample(
        self,
        obs: torch.Tensor,
        paths: torch.Tensor,
        sampler: SamplerSpec,
        generator: Generators,
    ) -> PlanSample:
        """Plans [B, T] for obs [B, 2, O] given the retrieved paths [B, 2, T] (with a
        ``SeedBatch``: obs and paths of every seed's rows)."""
        plan = self.denoise(self.condition(obs, paths), sampler, generator)
        scores = self.layout.action_scores(plan).float()
        return PlanSample(actions=scores.argmax(dim=-1), action_scores=scores)


def step_plans(
    planner: Planner, batch: Batch, sampler: SamplerSpec, generator: torch.Generator
) -> torch.Tensor:
    """What KEPP's code scores its step model by (``step/main_distributed.py:L263-305``, PDPP's
    ``validate`` on the step model's output): the predicted ends around middle rows that its
    projection zeroed, whose argmax is action 0. [B, T] int64."""
    assert isinstance(planner, KeppPlanner)
    ends = planner.step_model.predict_ends(batch.obs, sampler, generator)
    plans = ends.new_zeros(ends.shape[0], planner.dims.horizon)
    plans[:, 0], plans[:, -1] = ends[:, 0], ends[:, 1]
    return plans


def step_loss(model: Callable[..., Any], batch: Batch) -> StageLoss:
    out = model(batch.obs, batch.actions)
    return StageLoss(out.loss, {"action_error": out.action_error})


class KeppPlanner(Planner):
    """The step model, the knowledge graph (a buffer) and the plan model."""

    gt_ends = True  # a baseline: the paper gives it the GT first and last actions
    graph_weights: torch.Tensor  # float64 [A, A], row-normalised out-edges
    graph_order: torch.Tensor  # int64 [A, A], the edges' first-seen ranks (ties, as KEPP's DFS)

    def __init__(self, config: RunConfig, dims: DataDims):
        super().__init__(config, dims)
        self.step_model = StepModel(config.model, dims)
        self.plan_model = PlanModel(config.model, dims)
        self.register_buffer("graph_weights", torch.zeros(dims.n_actions, dims.n_actions).double())
        self.register_buffer("graph_order", torch.zeros(dims.n_actions, dims.n_actions).long())
        self._graph: KnowledgeGraph | None = None  # built from graph_weights when first asked
        self._walks: dict[int, dict[int, list[Walk]]] = {}  # start -> end -> its best walks
        self._train_paths: torch.Tensor | None = None  # [R, 2, T] by window row (``prepare``)

    @property
    def label(self) -> str:
        return "KEPP"

    def stages(self, train: TrainConfig) -> list[Stage]:
        return [
            Stage("step", "step_model", step_loss, train.step, ema=True, own_plans=step_plans),
            Stage(
                "plan",
                "plan_model",
                self._plan_loss,
                train.diffusion,
                ema=True,
                validates=True,
                prepare=self._retrieve_train_paths,
            ),
        ]

    def read_store(self, splits: TrainSplits) -> None:
        """The graph from the store's transitions table (one line when it is missing)."""
        graph = KnowledgeGraph.from_matrix(splits.ws.transitions(), splits.ws.transition_order())
        self.graph_weights.copy_(torch.from_numpy(graph.weights))
        assert graph.order is not None  # made from the table's first_seen just above
        self.graph_order.copy_(torch.from_numpy(graph.order))
        self._forget_graph()

    def load_state_dict(self, state_dict: Any, strict: bool = True, assign: bool = False) -> Any:
        self._forget_graph()  # another graph: the cached walks are not its walks
        return super().load_state_dict(state_dict, strict, assign)

    def _forget_graph(self) -> None:
        self._graph, self._walks = None, {}

    def retrieve(self, ends: torch.Tensor) -> torch.Tensor:
        """KEPP's two paths of the model's horizon per (start, end): [B, 2] -> [B, 2, T] int64."""
        if self._graph is None:
            order = self.graph_order.cpu().numpy()
            self._graph = KnowledgeGraph(self.graph_weights.cpu().numpy(), order)
        horizon, found = self.dims.horizon, []
        for start, end in ends.tolist():
            if start not in self._walks:  # one search from a start serves all its ends
                self._walks[start] = self._graph.walks_from(start, horizon)
            found.append(kepp_paths(self._walks[start].get(end, []), start, end, horizon))
        return torch.tensor(found, dtype=torch.long, device=ends.device).view(-1, 2, horizon)

    def _retrieve_train_paths(self, windows: TrainWindows) -> None:
        """The paths of every train window from the (EMA) step model's ends, sampled once as
        KEPP's ``step/inference.py`` does (DDIM), with a generator of its own so that a resumed
        run draws the same ones."""
        source = windows.averaged if isinstance(windows.averaged, KeppPlanner) else self
        sampler = SamplerSpec("ddim", self.config.model.diffusion.sample_steps)  # its if_jump
        generator, rows, ends = None, [], []
        for batch in windows.batches():
            if generator is None:
                generator = torch.Generator(batch.obs.device).manual_seed(self.config.train.seed)
            rows.append(batch.index)
            ends.append(source.step_model.predict_ends(batch.obs, sampler, generator))
        index = torch.cat(rows)
        table = index.new_zeros(int(index.max()) + 1, 2, self.dims.horizon)
        table[index] = self.retrieve(torch.cat(ends))
        self._train_paths = table

    def train_paths(self, index: torch.Tensor) -> torch.Tensor:
        """The paths retrieved for train window rows ``index`` [B]: [B, 2, T] int64 (the plan
        model's training conditions)."""
        assert self._train_paths is not None, "the plan stage's prepare retrieves the paths"
        return self._train_paths[index]

    def _plan_loss(self, model: Callable[..., Any], batch: Batch) -> StageLoss:
        out = model(batch.obs, self.train_paths(batch.index), batch.actions)
        return StageLoss(out.loss, {"action_error": out.action_error})

    batches_seeds = True

    @torch.no_grad()
    def sample(self, inputs: Conditions, sampler: SamplerSpec, generator: Generators) -> PlanSample:
        """The step model's ends, their two paths, the plan model's plan (one generator; a
        ``SeedBatch`` retrieves the paths of every seed's ends)."""
        ends = self.step_model.predict_ends(inputs.obs, sampler, generator)
        obs = expand(generator, inputs.obs)
        return self.plan_model.sample(obs, self.retrieve(ends), sampler, generator)

    def sampler_label(self, sampler: SamplerSpec) -> str:
        return sampler.label(self.config.model.diffusion.n_steps)

    def parameter_summary(self) -> str:
        edges = int((self.graph_weights > 0).sum())
        return (
            f"parameters: step model {format_count(parameter_count(self.step_model))}, plan "
            f"model {format_count(parameter_count(self.plan_model))}; knowledge graph {edges} "
            f"edges over {self.dims.n_actions} actions"
        )


def _end_rows(x: torch.Tensor) -> torch.Tensor:
    """x [B, T, N] with every middle row zeroed (the end rows kept)."""
    ends = torch.zeros(x.shape[1], 1, dtype=x.dtype, device=x.device)
    ends[0], ends[-1] = 1.0, 1.0
    return x * ends
