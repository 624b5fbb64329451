"""The settings of ``train.py``'s stages and its presets (paper Sec. IV; steps 2-4b).

One frozen dataclass per stage, every field commented with why it has its value:
:class:`FitConfig` (step 2, the autoencoder), :class:`FlowConfig` (step 3, the latent flow),
:class:`TMOConfig` (step 4, Trajectory Manifold Optimisation, and step 4b, its continuation with
the release-window term, :func:`window_continuation`). A :class:`Preset` bundles a model size
with one config per stage; :func:`presets` gives the three of ``python train.py --quick``, the
default and ``--paper`` for one robot. Each stage's config is recorded in its checkpoint, and a
stage is resumed only with the same settings.

Step 4b's window term is bounded by the robot's W* map, the widest release window its limits
allow at each task (``bench/window_limit.py`` writes it; :func:`window_limit_table` reads it
through ``ballistics.window_limit_map``). A robot without a measured map gets every offset
everywhere, and a note says so.

Also here: :func:`quick_collection`, the handful of throws ``train.py --quick`` collects for a
robot without a dataset. Units: rad, s, m.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Callable

import ballistics
import collect
import dmmp
from robot import RobotDescription

Log = Callable[..., None]  # print-like
ROOT = os.path.dirname(os.path.abspath(__file__))
# bench/window_limit.py's W* map of each robot it has measured (the Panda's was measured before
# robots were named, hence its plain name). A robot without a file here has no window limit.
WINDOW_LIMIT_MAPS = {"panda": os.path.join("results", "window_limit_map.csv"),
                     "fr3": os.path.join("results", "window_limit_fr3_map.csv")}


@dataclasses.dataclass(frozen=True)
class FitConfig:
    """Step 2: the autoencoder on eq. (3)."""

    steps: int = 20000  # 30,000 took 992 s once (31 steps/s), 21 steps/s today; see docs/NOTES.md section 18
    batch: int = 128
    lr: float = 1e-3  # cosine-decayed to zero
    recon_floor: float = 0.1  # added to c(t) of eq. (3); 0 is the paper's weight
    recon_derivatives: int = 2  # also fit dq (1) and ddq (2); 0 is the paper's loss
    recon_time_scale: float = 0.25  # [s] converts dq, ddq errors to radians
    # Weight of |z[:, :2] - (r, h) scaled to [-1, 1]|^2: two latent coordinates made to carry
    # the task (this project's extension; 0 is the paper's unsupervised autoencoder). Without
    # it the tasks' latents overlap in ways no decoder of z alone can undo (README "Task
    # coordinates in the latent"): TMO stalled at 0.085 m mean error, with it 0.034 m (before
    # the growing TMO weights of TMOConfig.weight_growth, which took it to 0.015 m).
    task_latent_weight: float = 1.0
    # Weight of the landing error^2 [m^2] of each reconstructed throw, released at its decoded
    # eta (dmmp.Decoder.landing_error): the release state is what success depends on, and eq. (3)
    # weighs it no more than the rest of the motion (this project's extension; 0 is the paper's
    # eq. (3) alone). At 100, autoencoded training throws land 0.23 cm from their targets instead
    # of 3.2 cm, and flow samples before TMO 1.1 cm instead of 17 cm (docs/NOTES.md, section 11).
    release_weight: float = 100.0
    # Weight [1/s^2] of eq. (3)'s release-time term (eta_hat - eta)^2 (1 is the paper's). At 1 beside
    # release_weight 100 the fit lands its reconstructions by decoding every release at one time and
    # from one pose, not the data's (docs/NOTES.md section 28); at 100 it keeps the data's release
    # times (0.002 s median), and the FR3's model is trained so. 1 stays the default until the
    # Panda's model is retrained with it, so that `python train.py` reproduces the shipped one.
    eta_weight: float = 1.0
    # Global gradient-norm clip (0: off). The landing loss has rare huge gradients (a ball that
    # barely reaches the target height): at release_weight 100 over 30,000 steps the fit blew up
    # three times without a clip, and the task coordinates of the latent were lost each time.
    grad_clip: float = 1.0


@dataclasses.dataclass(frozen=True)
class FlowConfig:
    """Step 3: flow matching of p(z | tau) on the encoded dataset."""

    steps: int = 30000  # about 2 min; 8,000 left flow samples 0.23 m off (median), 30,000 0.18 m
    batch: int = 256
    lr: float = 1e-3  # cosine-decayed to zero


@dataclasses.dataclass(frozen=True)
class TMOConfig:
    """Step 4: fine-tune the decoder on w_recon L_recon + E[J + W^T ReLU(C)^2] (eq. (6), (7))."""

    steps: int = 16000  # 19,000 took 2,614 s eager (about 7 steps/s); see docs/NOTES.md section 18
    batch: int = 64  # tasks tau ~ U(T), one z ~ p(z | tau) each, per step
    times: int = 32  # t ~ U[0, T] per trajectory per step (stratified)
    lr: float = 3e-4  # after a linear warm-up; 1e-3 without one wrecked the manifold in its first steps
    warmup: int = 500  # steps of linear learning-rate warm-up
    grad_clip: float = 1.0  # global gradient-norm clip (0: off); the ReLU^2 penalty has rare huge gradients
    w_recon: float = 1.0  # weight of the reconstruction loss on a data batch
    recon_batch: int = 64
    recon_floor: float = 0.1  # as FitConfig
    recon_derivatives: int = 2
    recon_time_scale: float = 0.25
    eta_weight: float = 1.0  # as FitConfig
    task_weight: float = 100.0  # J_task is error^2 [m^2]; x100 makes 4 cm cost as much as 0.4 rad^2 s
    constraint_weight: float = 10000.0  # W, the same for every (normalised) row: a 3 % excess costs 9
    # Both weights grow geometrically over the run, by this factor at its end (1: constant, the
    # paper's). As the landing error shrinks, its gradient (~ weight x error) shrinks with it and
    # the reconstruction and jerk terms take over; growing weights keep pulling the error down,
    # and the constraint weight grows with the task's so that precision is not bought with limits.
    # SR seen / unseen: 12,000 steps at 1: 76 / 79 %; 16,000 at 100: 94 / 96 %; 19,000 at 300: 95.5 / 97.2 %
    weight_growth: float = 300.0
    constraint_offset: float = 0.02  # penalise C + offset: a 2 % buffer inside the margined limits
    # The rate limits peak at the release, an instant that 32 random times rarely hit: also
    # check each trajectory at eta + k * release_spread / release_points for |k| <= points // 2.
    release_points: int = 5
    release_spread: float = 0.1  # [s] total width of those extra times around eta
    # Release tolerance: the landing errors of each throw released at eta -+ each of
    # window_offsets also enter the task loss, weighted window_weight x the task weight, so that
    # a gripper that opens a few ms early or late still lands (0: off). See docs/NOTES.md.
    window_weight: float = 0.0
    window_offsets: tuple = ballistics.WINDOW_OFFSETS  # [s] (5, 10 ms: the planner's window estimate's too)
    # The physical limit W*(r, h) [s] of the robot on a full (r, h) grid, as (r [m], h [m], W* [s])
    # triples (bench/window_limit.py's CSV, :func:`window_limit_table`): an offset enters the term
    # only where it is at most window_reach x W* at the task, so that no throw is pulled towards a
    # window the limits cannot give (at the Panda's far, high corner W* is 4.5 ms). Empty: every
    # offset, everywhere.
    window_limit: tuple = ()
    window_reach: float = 0.9
    # Step 4c: the share of each batch drawn from the far strip of the task space (the last
    # edge_strip of [r_min, edge] at each h; tmo.sample_tasks). 0: every task uniform.
    edge_share: float = 0.0
    edge_strip: float = 0.15
    # The weight of the constraint rows at the release points once more, as their own mean (0: off).
    # In the mean over every sampled time they weigh 1 / (times + release_points) each, so a
    # throw that lands by breaking the Cartesian cap at its release alone pays little for it.
    release_penalty: float = 0.0
    # The misses' tail: tail_weight x the task weight x ReLU(error - tail_from)^2 [m^2], once more in
    # the task loss (0: off). Success is an error under 4 cm; the squared error weighs a throw 4.5 cm
    # off little more than one 3.5 cm off, and 2 % of the FR3's samples end just outside it.
    tail_weight: float = 0.0
    tail_from: float = 0.03  # [m]
    # Run the constraint rows (FK, RNEA, capsules and their backward) through torch.compile: the
    # same sums, fused; eager they are thousands of small per-joint products a step.
    compiled: bool = False

    def weights(self, step: int) -> tuple[float, float]:
        """(task weight, constraint weight W) at ``step`` of ``steps``."""
        grow = self.weight_growth ** (min(max(step, 0), self.steps) / self.steps)
        return self.task_weight * grow, self.constraint_weight * grow


GMM_COMPONENTS = (1, 2, 3, 4, 6, 8)  # candidates for the MMP mixtures, chosen on held-out latents
# ... with the covariance regularisation (added to each diagonal of the standardised latents'
# covariances): ~100 latents per task in 32 dimensions leave a full covariance poorly estimated.
GMM_REGS = (1e-3, 1e-2, 1e-1, 3e-1)


# The pipeline's stages in order, each a field of :class:`Preset` (window, edge and tail may be None)
STAGES = ("fit", "flow", "tmo", "window", "edge", "tail")


@dataclasses.dataclass(frozen=True)
class Preset:
    """Sizes and budgets of one pipeline run."""

    name: str
    model: dmmp.DMMPConfig
    fit: FitConfig
    flow: FlowConfig
    tmo: TMOConfig
    window: TMOConfig | None = None  # step 4b: TMO continued with the release-tolerance term (None: none)
    edge: TMOConfig | None = None  # step 4c: 4b continued near the reach edge (None: none)
    # step 4d: 4c continued with the misses' tail term (None: none; ``train.py --tail-steps`` adds it
    # to a preset with a step 4c; not in the shipped FR3 model, docs/NOTES.md section 37)
    tail: TMOConfig | None = None
    # MMP's mixtures: the (components, regularisation) candidates chosen among on held-out latents
    gmm_components: tuple = GMM_COMPONENTS
    gmm_regs: tuple = GMM_REGS


def window_continuation(tmo: TMOConfig, steps: int, weight: float, limit: tuple = ()) -> TMOConfig:
    """Step 4b: TMO continued from ``tmo``'s end for ``steps`` steps at its final weights (no further
    growth), lr 1e-4 after 100 warm-up steps, with the release-tolerance term at ``weight``
    (``TMOConfig.window_weight``). A short continuation, because the full TMO run already holds
    the limits and lands; the term then widens the release windows (docs/NOTES.md section 13)."""
    return dataclasses.replace(at_final_weights(tmo), steps=steps, lr=1e-4,
                               warmup=min(100, max(1, steps // 10)), window_weight=weight, window_limit=limit)


def at_final_weights(cfg: TMOConfig) -> TMOConfig:
    """``cfg`` with its task and constraint weights where its growth ends them, and no further growth."""
    grow = cfg.weight_growth
    return dataclasses.replace(cfg, task_weight=cfg.task_weight * grow,
                               constraint_weight=cfg.constraint_weight * grow, weight_growth=1.0)


def edge_continuation(window: TMOConfig, steps: int, share: float = 0.5, offset: float = 0.01,
                      release_penalty: float = 0.3) -> TMOConfig:
    """Step 4c: ``window`` (step 4b) continued for ``steps`` steps with ``share`` of each batch drawn
    near the reach edge (``TMOConfig.edge_share``), the buffer inside the limits cut to ``offset``, and
    the rows at the release points weighed once more by ``release_penalty`` (``TMOConfig``).
    At the FR3's edge every throw needs 2.84-2.90 m/s at the TCP against its 2.91 m/s planning cap:
    the 2 % buffer of steps 4 and 4b (2.85 m/s) leaves no throw that lands, and TMO had settled
    0.2-0.9 % over the cap there (docs/NOTES.md section 18)."""
    return dataclasses.replace(window, steps=steps, warmup=min(100, max(1, steps // 10)), edge_share=share,
                               constraint_offset=offset, release_penalty=release_penalty)


def tail_continuation(edge: TMOConfig, steps: int, weight: float = 10.0, start: float = 0.03) -> TMOConfig:
    """Step 4d: ``edge`` (step 4c) continued for ``steps`` steps with the tail term at ``weight``
    (``TMOConfig.tail_weight``) from ``start`` [m] (``TMOConfig.tail_from``): the throws that land
    just outside the 4 cm tolerance weigh more. After step 4c the FR3's misses were 2 % of its
    samples, 0.04-0.5 m off, 27 % of them within 0.05 m. Measured: no gain over as many more steps
    of step 4c, and the decoded release times closer together (docs/NOTES.md section 37)."""
    return dataclasses.replace(edge, steps=steps, warmup=min(100, max(1, steps // 10)), tail_weight=weight,
                               tail_from=start)


# step 4c of a robot with a reach edge (the FR3): 6,000 steps in one run gave the FR3 model of two
# rounds of 3,000 to within a kept sample per task (results/dmmp_fr3_edge6k_one_run.md); 12,000 took
# the release-time-weighted model's raw success from 96.7 / 97.0 % to 97.7 / 98.0 % and its fewest kept
# from 89 to 91 (results/dmmp_fr3_edge12k.md, docs/NOTES.md section 32)
DEFAULT_EDGE_STEPS = 12000
DEFAULT_WINDOW_STEPS = 1500  # step 4b of the default preset
DEFAULT_WINDOW_WEIGHT = 1.0  # chosen on bench/window_levers.py (docs/NOTES.md section 13)


def window_limit_table(description: RobotDescription, log: Log = print) -> tuple:
    """The W* map of ``description`` as ``(r [m], h [m], W* [s])`` triples (``TMOConfig.window_limit``),
    read from its CSV (:data:`WINDOW_LIMIT_MAPS`) by ``ballistics.window_limit_map``; ``()`` (every
    offset, everywhere) with a printed note where none has been measured."""
    relative = WINDOW_LIMIT_MAPS.get(description.name)
    path = None if relative is None else os.path.join(ROOT, relative)
    if path is None or not os.path.exists(path):
        where = relative or f"results/window_limit_{description.name}_map.csv"
        log(f"train: no W* map for the {description.name} ({where}; bench/window_limit.py measures one): "
            "the window term of step 4b takes every offset at every task")
        return ()
    # W* to the microsecond (the map's resolution is 10 us): the CSV's milliseconds then compare
    # equal to the values recorded in checkpoints (1e-3 * 4.5 is 0.0045000000000000005).
    return tuple((r, h, round(w, 6)) for r, h, w in ballistics.window_limit_map(path))


def presets(description: RobotDescription, log: Log = print) -> dict[str, Preset]:
    """quick (<= 3 min, for tests), default (<= 60 min on 2 cores), paper (the paper's sizes), for the
    robot ``description``: its W* map (:func:`window_limit_table`) bounds step 4b's window term."""
    limit = window_limit_table(description, log)
    tmo = TMOConfig(compiled=True)
    window = window_continuation(tmo, DEFAULT_WINDOW_STEPS, DEFAULT_WINDOW_WEIGHT, limit)
    edged = bool(description.task_space.edge)
    edge = edge_continuation(window, DEFAULT_EDGE_STEPS) if edged else None
    small = dmmp.DMMPConfig(width=64, depth=2, time_width=32, n_bases=32, flow_width=64, flow_depth=2,
                            encoder_points=50)
    return {
        "quick": Preset("quick", small, FitConfig(steps=300, batch=64), FlowConfig(steps=400, batch=128),
                        TMOConfig(steps=60, batch=16, times=16, recon_batch=16, warmup=10),
                        window_continuation(TMOConfig(steps=60, batch=16, times=16, recon_batch=16), 20,
                                            DEFAULT_WINDOW_WEIGHT, limit),
                        gmm_components=(1, 2), gmm_regs=(1e-2, 1e-1)),  # 4 candidates, not 24: seconds
        "default": Preset("default", dmmp.DMMPConfig(), FitConfig(), FlowConfig(), tmo, window, edge),
        "paper": Preset("paper", dmmp.DMMPConfig(width=1024, depth=5, time_width=512, flow_width=1024,
                                                 flow_depth=5),
                        FitConfig(steps=20000), FlowConfig(steps=20000), TMOConfig(steps=10000)),
    }


def quick_collection(description: RobotDescription) -> collect.CollectConfig:
    """The throws ``train.py --quick`` collects for a robot that has no dataset yet: 8 runs of the first
    4 seen tasks (r = 1.1 m), eager, at most 400 Adam iterations each (well under a minute on 2 cores
    for the FR3). Enough to run every stage, not to learn a useful manifold."""
    return collect.CollectConfig(robot=description.name, runs_per_task=8, max_iters=400, first_tasks=4,
                                 compiled=False)
