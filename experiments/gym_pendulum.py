"""Pendulum-v1 behind an event-triggered safety filter: keep |theta| <= theta_max.

The agent pushes the pendulum away from upright (or acts at random); the
:class:`~safefilter.integrations.gymnasium.SafetyFilterWrapper` filters its torque
through a CBF-QP on two relative-degree-2 barriers ``theta_max -+ theta`` (high-order
barriers, ``psi_1 = k (theta_max -+ theta) -+ omega``), re-solving only when the strong
trigger fires at an environment step.

Model of Pendulum-v1 (g = 10, m = l = 1, theta = 0 upright): ``theta'' = 15 sin(theta) + 3 u``,
``|u| <= 2``. Analytic ISSf constants over ``P = {|theta| <= theta_max, psi_1 >= 0}`` (as for
the built-in ``inverted_pendulum``): ``L_iota = sqrt(15^2 + k^2) + alpha sqrt(1 + k^2)``,
``F = sqrt((2 k theta_max)^2 + (15 sin(theta_max) + 3 * 2)^2)``.

Honesty about the guarantee: Theorem 1 is continuous-time. The strong trigger's MIET bound
here is ~3e-4 s and the environment steps every 0.05 s, so the continuous trigger's guarantee
does not cover this loop. The default here is the *sampled-data* strong trigger
(``sample_period`` = the env step, :mod:`safefilter.sampled`): it is checked only at the env
steps and fires when a term is at most the decrease it can suffer within one step, bounded
locally by interval evaluation of the model over the box the state can reach. The script
prints whether every event admitted the 0.05 s step (it does not: the terms start at
``sigma d = 0.05`` and the bound on their fall over 0.05 s is larger), and the largest sample
period that has a guarantee from the initial state. The env's integrator (semi-implicit Euler,
|omega| <= 8) is not the model's flow either.

Run: ``python experiments/gym_pendulum.py [--episodes 3] [--steps 200] [--policy push|random]
[--trigger sampled|strong]``.
"""

from __future__ import annotations

import argparse
import math

import gymnasium as gym
import numpy as np

import safefilter as sf
from safefilter.integrations.gymnasium import SafetyFilterWrapper
from safefilter.sampled import SampledMonitor, largest_admissible_period

THETA_MAX = 0.3  # rad; the torque bound holds theta at the limit while 15 sin(theta) + d <= 6
K = 1.0  # alpha_1(r) = K r in the HOCBF chain
ALPHA = 1.0  # the filter's alpha on psi_1
MARGIN = 0.1  # the strong margin d


def make_env(trigger: str = "sampled") -> SafetyFilterWrapper:
    """Pendulum-v1 wrapped in the safety filter (``render_mode=None``: headless).

    ``trigger``: ``"sampled"`` (the strong trigger checked at the env steps, with local
    decrease bounds) or ``"strong"`` (continuous-time, noticed at the env steps).
    """
    env = gym.make("Pendulum-v1")
    dt = float(env.unwrapped.dt)
    model = sf.ControlAffineSystem.from_expressions(
        ["omega", "15*sin(theta)"], [["0"], ["3"]], ["theta", "omega"], u_min=[-2], u_max=[2]
    )
    barriers = [
        sf.Barrier.high_order(f"{THETA_MAX!r} - theta", model, 2, [K], name="upper"),
        sf.Barrier.high_order(f"{THETA_MAX!r} + theta", model, 2, [K], name="lower"),
    ]
    L_iota = math.hypot(15.0, K) + ALPHA * math.sqrt(1 + K * K)
    F = math.hypot(2 * K * THETA_MAX, 15 * math.sin(THETA_MAX) + 6.0)
    issf = sf.ISSfConstants(alpha=ALPHA, iota=L_iota, d=MARGIN, F=F)
    return SafetyFilterWrapper(
        env,
        model,
        barriers,
        sf.Strong(0.5, sample_period=dt) if trigger == "sampled" else sf.Strong(0.5),
        state_fn=lambda obs: np.array([math.atan2(obs[1], obs[0]), obs[2]]),
        issf=issf,
        filter_options={"alpha": sf.Linear(ALPHA), "margin": MARGIN},
    )


def run(
    episodes: int = 3,
    steps: int = 200,
    seed: int = 0,
    policy: str = "push",
    trigger: str = "sampled",
) -> list[dict]:
    """Run ``episodes`` episodes of ``steps`` steps; one summary dict per episode."""
    env = make_env(trigger)
    rng = np.random.default_rng(seed)
    out = []
    for ep in range(episodes):
        obs, info = env.reset(seed=seed + ep, options={"x_init": 0.1, "y_init": 0.1})
        worst = abs(math.atan2(obs[1], obs[0]))
        events = 0
        for _ in range(steps):
            theta = math.atan2(obs[1], obs[0])
            if policy == "push":  # push away from upright, toward the limit
                action = np.array([2.0 if theta >= 0 else -2.0], dtype=np.float32)
            else:
                action = rng.uniform(-2, 2, size=1).astype(np.float32)
            obs, _r, term, trunc, info = env.step(action)
            worst = max(worst, abs(math.atan2(obs[1], obs[0])))
            events += int(info["safefilter"]["event"])
            if term or trunc:
                break
        sfi = info["safefilter"]
        mon = env.controller.monitor
        out.append(
            {
                "episode": ep,
                "steps": sfi["steps"],
                "solves": sfi["solves"],
                "max_abs_theta": worst,
                "final_theta": math.atan2(obs[1], obs[0]),
                "covered": env.covers_step,
                "sampled": mon.report() if isinstance(mon, SampledMonitor) else None,
            }
        )
    env.close()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--policy", choices=["push", "random"], default="push")
    parser.add_argument("--trigger", choices=["sampled", "strong"], default="sampled")
    args = parser.parse_args()
    cont = make_env("strong")
    print(
        f"env step dt = {cont.dt:g} s; strong trigger MIET bound = {cont.miet_bound:.3g} s; "
        f"continuous-time guarantee covers the env step: {'yes' if cont.covers_step else 'NO'}"
    )
    largest = largest_sampled_period()
    print(
        f"sampled-data strong trigger: largest sample period with a guarantee from the "
        f"initial state (local interval bound) = {largest:.3g} s"
        + (" (below the env step: no honest bound reaches it)" if largest < cont.dt else "")
    )
    settle = THETA_MAX - MARGIN / (ALPHA * K)
    print(
        f"limit theta_max = {THETA_MAX} rad; the margin d costs d/(alpha k): settles near {settle:.3f}"
    )
    for row in run(args.episodes, args.steps, args.seed, args.policy, args.trigger):
        sd = row["sampled"]
        cover = f"; guarantee covers the 0.05 s step: {'yes' if row['covered'] else 'NO'}" + (
            f" ({sd['resets_not_admissible']} of {sd['resets']} events not admissible)"
            if sd
            else ""
        )
        print(
            f"episode {row['episode']}: {row['solves']} solves in {row['steps']} steps, "
            f"max |theta| = {row['max_abs_theta']:.4f} (limit {THETA_MAX}), "
            f"final theta = {row['final_theta']:.4f}{cover}"
        )


def largest_sampled_period(x0=(0.1, 0.1)) -> float:
    """The largest sample period the sampled strong trigger admits at ``x0`` (local bound)."""
    env = make_env("sampled")
    x = np.asarray(x0, dtype=float)
    k = env.filter
    mon = env.controller.monitor
    return largest_admissible_period(mon, x, k.solve(x).u, hi=1.0)


if __name__ == "__main__":
    main()
