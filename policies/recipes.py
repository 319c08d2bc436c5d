"""Training recipes: :class:`TrainSettings` and the defaults per sim and policy kind.

:func:`default_settings` is what ``safety-train`` and the benchmark's cached checkpoints
(:func:`policies.train.ensure_trained`) train with; :func:`lerobot_config` turns settings into the small
CPU LeRobot ACT / Diffusion configs. The comments on the defaults record what each choice was measured
against (unfiltered successes over the seeded nominal evaluation episodes 1000-1019 unless stated).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from lerobot.configs.policies import PreTrainedConfig

__all__ = ["POLICY_KINDS", "TrainSettings", "default_settings", "lerobot_config"]

POLICY_KINDS = ("act", "diffusion", "mlp")


@dataclass(frozen=True)
class TrainSettings:
    """Demo, model and optimisation settings (defaults per sim and policy in :func:`default_settings`).

    A field added later defaults to the behaviour from before it existed: checkpoints store their settings
    (:func:`policies.train.settings_record`), and a stored record without the field reads as that default.

    Attributes
    ----------
    episodes
        Demo episodes.
    episode_steps
        Control periods per demo episode (fewer if the env terminates).
    sigma
        DART noise std per input (scalar or one per input), input units (N, N·m); ``None``: the plant's.
    noise_correlation
        DART noise autocorrelation per control period, in [0, 1) (0: white).
    steps
        Optimizer steps of behaviour cloning.
    batch_size
        Frames per mini-batch.
    lr
        AdamW learning rate (peak, with the cosine schedule).
    seed
        Demo seeds start here; also seeds torch (weight init) and the mini-batch draws.
    n_action_steps
        LeRobot: actions executed per plan (``None``: 10 ACT, 8 Diffusion).
    chunk_size
        Actions predicted per plan: ACT ``chunk_size`` (``None``: 10), Diffusion ``horizon`` (16).
    prediction_type
        Diffusion: what the denoiser predicts, ``"epsilon"`` (the noise) or ``"sample"`` (the actions).
    inference_steps
        Diffusion: DDIM denoising steps per plan.
    obs_steps
        Diffusion: observations per plan (``n_obs_steps``: the current one and those before it).
    sample_clip
        Diffusion: the sampler clips every denoising step to ±``sample_clip`` standard deviations of the
        demos' actions (``clip_sample_range``), and the training labels are clipped to the same range
        (a label the sampler cannot reach would only inflate the loss).
    unet_dims
        Diffusion: U-Net channels per level (``down_dims``; the horizon must be a multiple of
        ``2 ** len(unet_dims)``).
    dagger_rounds, dagger_episodes, dagger_steps
        DAgger: rounds of ``dagger_episodes`` rollouts of the learned policy (with the DART noise),
        relabelled by the expert and aggregated, each followed by ``dagger_steps`` optimizer steps on the
        aggregate.
    rollout_weight
        DAgger: how often a rollout frame is drawn relative to a demo frame (1: uniform).
    lr_schedule
        ``"constant"``, or ``"cosine"``: decay to 0 after a linear warm-up (2 % of the steps).
    ema_decay
        The weights kept are the exponential moving average of the optimizer's iterates, from the first,
        with this decay per step (``None``: the last iterate); each DAgger round starts from the average.
    task_features
        Push task (LeRobot): ``observation.environment_state`` is the task-relative features of
        :mod:`policies.push_features`.
    gravity_residual
        Push task (LeRobot): the model's action is the torque residual τ − g(q), N·m (g(q) added back by
        the postprocessor at run time).
    joint_damping
        With ``gravity_residual``: the residual is over the base controller ``g(q) − joint_damping · M(q) q̇``
        instead (1/s; :class:`policies.push_features.GravityCompensationStep`).
    """

    episodes: int = 20
    episode_steps: int = 1200
    sigma: float | tuple[float, ...] | None = None
    noise_correlation: float = 0.0
    steps: int = 3000
    batch_size: int = 64
    lr: float = 1e-3
    seed: int = 0
    n_action_steps: int | None = None
    chunk_size: int | None = None
    prediction_type: str = "epsilon"
    inference_steps: int = 10
    obs_steps: int = 2
    sample_clip: float = 5.0
    unet_dims: tuple[int, ...] = (64, 128)
    dagger_rounds: int = 0
    dagger_episodes: int = 10
    dagger_steps: int = 2000
    rollout_weight: float = 1.0
    lr_schedule: str = "constant"
    ema_decay: float | None = None
    task_features: bool = False
    gravity_residual: bool = False
    joint_damping: float = 0.0

    def __post_init__(self) -> None:
        if not self.joint_damping >= 0.0:
            raise ValueError(f"joint_damping must be ≥ 0 (1/s), got {self.joint_damping}")
        if self.joint_damping and not self.gravity_residual:
            raise ValueError("joint_damping brakes the base controller of gravity_residual: set both")


#: Push demos: whole episodes, white DART noise at the plant's σ. (Correlated noise, ρ = 0.95 at 0.3 σ,
#: drifts the arm sideways as a biased learner does, but the MLP trained on it pushed 3/20 against 11/20.)
_PUSH_DEMOS: dict[str, Any] = {"episodes": 80, "episode_steps": 2400}

#: Push learning (LeRobot): the raw observation alone (tool, cube and target in the base frame) left ACT
#: at 5/20 and Diffusion at 0/20; the push-line features and the τ − g(q) residual bring ACT to 20/20.
_PUSH_LEARNING: dict[str, Any] = {**_PUSH_DEMOS, "task_features": True, "gravity_residual": True}

_DEFAULTS: dict[tuple[str, str], dict[str, Any]] = {
    ("cartpole", "act"): {},
    ("cartpole", "diffusion"): {"steps": 3000},
    ("cartpole", "mlp"): {"steps": 4000, "batch_size": 256},
    # The wrist joints are fast (closed-loop ω ≈ 50 rad/s on joint 7): an open-loop 10-step (42 ms)
    # chunk destabilizes them, so the arm's ACT re-plans every period and executes the first action.
    ("arm", "act"): {"episodes": 20, "episode_steps": 480, "n_action_steps": 1},
    ("arm", "diffusion"): {"episodes": 20, "episode_steps": 480},
    ("arm", "mlp"): {"episodes": 20, "episode_steps": 480, "steps": 4000, "batch_size": 256},
    # The push: whole 10 s episodes (approach, push, return, settle), the same fast wrist as the arm.
    # ACT (chunk 1): behaviour cloning alone (12 000 steps) pushed 20/20 on one machine and 14/20 (seeds
    # 0-19: 10/20) when the same recipe was trained on another; every failure a push that succeeded, then a
    # joint-rate and joint-limit violation on the way home (the fast wrist, in states the demos never
    # visit). DAgger teaches those states: 8000 steps and 2 rounds of 8 rollouts 19/20 (seeds 0-19:
    # 20/20), 273 s on one thread; 12 000 steps and 3 rounds of 10 rollouts 20/20 (20/20) in 676 s.
    # With the log-scale cube distance (12 task features), seeds 1000/2000/0/3000-3019: that recipe 80/80
    # (260 s of CPU), this one (6000 steps, 2 rounds of 8 rollouts and 1500 steps) 80/80 in 237 s.
    ("arm_push", "act"): {
        **_PUSH_LEARNING,
        "steps": 6000,
        "n_action_steps": 1,
        "chunk_size": 1,
        "dagger_rounds": 2,
        "dagger_episodes": 8,
        "dagger_steps": 1500,
    },
    # Diffusion: each label past the current one depends on DART noise not yet drawn, so a long horizon
    # is mostly irreducible loss (horizon 8, n_action_steps 4: 0/20, loss ~0.3 with either target);
    # horizon 4 (t−1 … t+2), re-planned every 2 periods, the denoiser predicting the clean sample: 5/20,
    # one DAgger round of 8 rollouts: 7/20, its failures systematic (10 of 13 never reach the cube: the
    # tool descends early, onto the table or the cube's top). First-action error at 200 demo states,
    # joints 1/2 (N·m): that recipe 3.3/3.3, ACT 0.3/0.9; one observation (the state holds the rates; two
    # let the model read the last executed torque off the acceleration) and horizon 2 (t, t+1, one U-Net
    # level) 1.2/3.0; channels 64, batch 256 1.0/2.6 (more frames per CPU-second). DDIM 2-20 steps: the
    # same error, so 3. Behaviour cloning alone still stalls low over the cube (0/10): each DAgger round
    # teaches the lift out of those states, 3 rounds of 10 rollouts 13/20 (channels 128, batch 64: 11/20).
    # It saturates there: 5 rounds of 8 rollouts 12/20; 8000 steps, 2 rounds with rollout frames drawn 3x
    # and a plan every period 13/20; the denoiser predicting the noise 10/20. What failed was systematic:
    # the tool descended early and stalled on the cube's top where the first expert switched to lifting,
    # or the push ended 2-6 cm short. With the continuous expert (v2) 11/20: the descent overshot onto the
    # table, and DAgger's relabelled rollouts held labels up to 233 std beyond the sampler's ±5 std that
    # swamped the loss; labels clipped to that reach (sample_clip) 13/20 (both at ±20 std 7/20), every
    # failure at the push's end or after (the tool dipping onto the table, joint limits on the way home).
    # Expert v3 (pushing at 2.5 cm, a lifted tool counting 1.5 cm as done): 14/20, five of the six
    # failures lift with the cube 2.0-2.9 cm from the target, one exceeds a joint rate on the way home.
    # Expert v4, this recipe: 17/20 (seeds 0-19: 15/20, four failures 2.1-2.7 cm short; seeds 2000-2019 and
    # 3000-3019: 15/20 each, nine of ten failures 2.1-2.6 cm short: 62/80 in all). At about the same cost,
    # 4 rounds of 8 rollouts and 1500 steps 16/20 (17/20); rollout frames drawn 2x 17/20 (13/20).
    # Cheaper recipes lose pushes (seeds 1000-1019, 2000-2019, 0-19, 3000-3019): 3000 steps and 3 rounds
    # of 8 rollouts with 1500 steps each trained in 496 s on one thread (this recipe ~830 s) and pushed
    # 15/14/13/10, 52/80, seven of its 28 failures on joint limits or rates (1-36 unsafe steps); 4000 steps
    # and 3 rounds of 10 with 1500 steps, 578 s: 11/20 and 13/20. All of the above saw 11 task features;
    # the cube's distance on a log scale (log_cube_to_target, 12 features) resolves where the push is
    # done: this recipe with 10 rollouts per round 70/80 (16/18/17/19; the cube 0.6-2.3 cm from the target
    # in 79 of 80; failures:
    # 4 joint-rate excesses on the way home, mostly joint 7, 2 in the approach, 2 one-step link contacts
    # with the table after the push, 2 pushes 2.1-2.3 cm short), 848 s of CPU; with 2 DAgger rounds 67/80
    # (18/17/16/16), five of its failures pushes that never reached the target; 4000 steps 65/80; DAgger
    # rounds of 1500 steps 64/80. A smaller batch buys little: an optimizer step takes ~53 ms at 256,
    # ~48 ms at 192 and ~39 ms at 128 (convolution, GroupNorm and Mish kernels on (batch, 64, 2) tensors,
    # plus a fixed ~25 ms); batch 128 trained in 563 s of CPU and pushed 17/16/15/16 (64/80), batch 64
    # 9/20 and 2/20 on the first two sets; 4000 steps and DAgger rounds of 1500 at lr 2e-3 48/80. Fewer
    # rollouts hold, this recipe: 6 per round (18 instead of 30) pushed 18/17/19/17 (71/80), its rollouts
    # 89 s of wall time against 152 s for 10 per round in the run beside it. One training is one draw,
    # and draws of one recipe differ widely: that recipe with the U-Net's convolutions computed as an
    # unfold and one matrix product (the same operation in another rounding order, 46 → 37 ms per
    # optimizer step: policies.convolution) pushed 10/11/9/10 (40/80) against 71/80; so none of the
    # single-draw comparisons above is conclusive by itself. The draws are the last iterates of a noisy
    # optimization; this recipe keeps the exponential moving average of the weights instead (decay 0.999
    # per step, a time constant of 1000 steps; Chi et al., "Diffusion Policy", RSS 2023, train with one
    # too): with the matrix-product convolutions 19/19/19/17 (74/80); all of it on seed 1 (its own demos,
    # initial weights and batches) 12/16/12/12 (52/80), seed 2 13/12/16/15 (56/80), seed 3 16/18/14/18
    # (66/80): the average does not make the draws alike, and over draws the recipe pushes ~78 %. Batch 128
    # with the average trains in 372 s of CPU instead of 591 s and pushed 50/80 (seed 0) and 59/80 (seed 1).
    # Nor does the sampler help, on seeds 1000-1019 (LeRobot's sampling: seed 0 19/20, seed 1 12/20, seed 2
    # 13/20, each draw's failures mostly joint-rate excesses): DDIM from a zero initial sample
    # (select_action's noise) 11/20 on seed 0, the mean of 4 samples per plan 9/20 and 13/20 on seeds 1 and
    # 2, a plan every period (n_action_steps 1 at run time) 9/19 and 11/18 there; 6 DDIM steps at run time
    # (the same weights) 18/20 on seed 0, and on seeds 1 and 2 14/20 and 16/20, with seeds 2000-2019 14/20
    # and 14/20 (3 steps: 16/20 and 12/20): 76 of those 100 against 72, for 1.6x the U-Net calls.
    # Where the draws fail: 11 of the 15 failures of seeds 1 and 2 over seeds 1000-1019 (3 steps) exceed a
    # joint rate, first at 7.5-9.9 s of the 10 s, after the push (the return and settling; joint 7 in 6),
    # 3 end with no unsafe step but the cube not within 2 cm, 1 puts a link below the table.
    # Nor does the output in acceleration coordinates help (expert v4): the model's action the joint
    # accelerations M(q)^-1 (tau - n(q, qd)), the postprocessor's inverse dynamics (RNEA) giving
    # tau = M(q) a + n(q, qd) at the observed state (the coordinates in which the arm is a double
    # integrator; final loss 0.14-0.15 against 0.22-0.25) pushed 14/20, 16/20 and 5/20 on seeds 0, 1 and 2
    # (seeds 2000-2019: 16/20 and 16/20 on seeds 0 and 1; against 19/20 and 16/20), seed 2's draw
    # exceeding joint rates in 14 of its 15 failures (seed 1's draw, episode 1008, hovered above the cube
    # after the expert's lift-and-push-again, PushExpert's slow_distance). Nor demos of an expert that
    # pushes once (four times the lateral tolerance at the target; gravity residual again): 14/20 and
    # 17/20 on seeds 0 and 1, 6 of the 9 failures 2.0-3.1 cm short, 2 a link on the table, 1 no push.
    # Nor more demos: 120 episodes instead of 80 pushed 12/20 and 8/20 on seeds 1 and 2 (317 k frames,
    # 622-631 s of CPU), every failure of seed 1 a joint-rate excess, 9 of seed 2's 12 a link on the table:
    # each draw fails in its own way.
    # Where the draws failed alike: seed 1's draw, traced over seeds 1000-1019 (ad hoc: the learner's
    # torque and the expert's label at the same observation), failed 7 times, each a joint's rate running
    # away after the push (joints 2, 3, 4, 7, lifting or on the way home) while the learner's torque on it
    # stayed nearly constant and the expert's label braked harder and harder (joint 2: the learner -35 to
    # -50 N·m, the label -14 -> +48). Outside the states the demonstrations visit the network's output barely
    # depends on q̇, and a constant error of 0.008 N·m on the wrist (M_77 = 0.001 kg·m²) is 8 rad/s². So the
    # model now learns the residual over a base controller that brakes every joint, g(q) − d M(q) q̇ with
    # d = 10/s (a third of the expert's 30/s joint loop), which the postprocessor adds back at the observed
    # state (residual policy learning: Silver et al., "Residual Policy Learning", 2018; Johannink et al.,
    # ICRA 2019): the same expert and demos, and an error that does not depend on q̇ settles at a rate of
    # error / (d M) instead of running away. The four draws on the four seed sets (1000/2000/0/3000-3019):
    # seed 0 19/19/20/20 (78/80; 74/80 without), seed 1 18/17/19/15 (69/80; 52/80), seed 2 80/80 (56/80),
    # seed 3 80/80 (66/80): 307/320, 95.9 % (95 % Clopper-Pearson 93.2-97.8 %; without, 77.5 %), every draw
    # at 80 % or more; final losses 0.14-0.15 (0.22 without). Of seed 1's 11 failures 9 are one step on a
    # joint limit (the one traced: joint 4 at its 2.094 rad in a second push), 2 end short.
    # Fewer optimizer steps hold, this recipe: 4000 of behaviour cloning and DAgger rounds of 1500 (8500 in
    # all instead of 12 000; the rounds and their rollouts unchanged), each draw on its own demos as above:
    # seed 0 19/19/20/20 (78/80), seed 1 20/18/17/18 (73/80), seed 2 80/80, seed 3 20/19/20/20 (79/80):
    # 310/320, 96.9 % (94.3-98.5 %), no failure with an unsafe step but one (a link on the table for a
    # step), final losses 0.17-0.18, trained in 474-574 s of CPU on one thread with the other core busy
    # (the 12 000-step recipe: 645-742 s in make bench runs).
    ("arm_push", "diffusion"): {
        **_PUSH_LEARNING,
        "steps": 4000,
        "batch_size": 256,
        "obs_steps": 1,
        "chunk_size": 2,
        "n_action_steps": 2,
        "unet_dims": (64,),
        "prediction_type": "sample",
        "inference_steps": 3,
        "lr_schedule": "cosine",
        "dagger_rounds": 3,
        "dagger_episodes": 6,
        "dagger_steps": 1500,
        "ema_decay": 0.999,
        "joint_damping": 10.0,
    },
    ("arm_push", "mlp"): {**_PUSH_DEMOS, "steps": 8000, "batch_size": 256},
}


def default_settings(sim: str, policy: str) -> TrainSettings:
    """The defaults used by ``safety-train`` and the benchmark.

    Parameters
    ----------
    sim
        A plant of :data:`policies.plants.PLANTS` (``"cartpole"``, ``"arm"``, ``"arm_push"``).
    policy
        One of :data:`POLICY_KINDS`.

    Returns
    -------
    TrainSettings
        The recipe of ``sim`` and ``policy``.
    """
    return TrainSettings(**_DEFAULTS[(sim, policy)])


def lerobot_config(
    policy: str, input_features: dict, output_features: dict, s: TrainSettings
) -> PreTrainedConfig:
    """A small CPU LeRobot config (lerobot notes §1); ENV is normalized explicitly (it is not by default).

    Parameters
    ----------
    policy
        ``"act"`` or ``"diffusion"``.
    input_features, output_features
        LeRobot ``PolicyFeature`` dicts (observation keys; ``action``).
    s
        The settings (chunk, horizon, Diffusion's model and sampler fields).

    Returns
    -------
    PreTrainedConfig
        An ``ACTConfig`` or a ``DiffusionConfig`` on the CPU.
    """
    from lerobot.configs.types import NormalizationMode

    nm = {
        "STATE": NormalizationMode.MEAN_STD,
        "ENV": NormalizationMode.MEAN_STD,
        "ACTION": NormalizationMode.MEAN_STD,
    }
    common = dict(input_features=input_features, output_features=output_features, device="cpu")
    if policy == "act":
        from lerobot.policies.act.configuration_act import ACTConfig

        return ACTConfig(
            chunk_size=s.chunk_size or 10,
            n_action_steps=s.n_action_steps or 10,
            dim_model=64,
            n_heads=4,
            dim_feedforward=256,
            n_encoder_layers=2,
            n_decoder_layers=1,
            n_vae_encoder_layers=1,
            latent_dim=16,
            use_vae=False,
            dropout=0.0,
            normalization_mapping=nm,
            **common,
        )
    if policy == "diffusion":
        from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

        return DiffusionConfig(
            n_obs_steps=s.obs_steps,
            horizon=s.chunk_size or 16,
            n_action_steps=s.n_action_steps or 8,
            down_dims=tuple(s.unet_dims),
            kernel_size=3,
            n_groups=8,
            diffusion_step_embed_dim=32,
            noise_scheduler_type="DDIM",
            num_train_timesteps=100,
            num_inference_steps=s.inference_steps,
            prediction_type=s.prediction_type,
            # The sampler clips every denoising step to ±clip_sample_range (default 1: MEAN_STD actions
            # would be clipped at ±1 std). MIN_MAX fits [-1, 1] but the push's rare transients stretch the
            # range to ~10 std (joint 1: ±27 N·m, std 2.5 N·m): MEAN_STD, clipped at 5 std, resolves more.
            normalization_mapping=nm,
            clip_sample_range=s.sample_clip,
            **common,
        )
    raise ValueError(f"unknown LeRobot policy {policy!r}")
