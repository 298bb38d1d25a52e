"""Rows of the plant-mismatch matrix on exp1 (docs/robustness.md): each mismatch alone and
together, with the paper's IMC and with the estimator, for Flat-MPC and NL-MPC.

    python benchmarks/robustness_rows.py [--te 0.1]

Prints a markdown table: rms and max of the image error after the transient (px), exits
from the image (steps outside its bounds), and the rms change of w per period after 5 s.
"""

from __future__ import annotations

import argparse
import re
import tomllib

import numpy as np

from flatvpc.report.metrics import metrics
from flatvpc.sim import scenario as S
from flatvpc.sim.runner import simulate

ROWS = {
    "perfect plant": ("", ""),
    "heading 5 deg": ("model_theta0_error_deg = 5.0\n", ""),
    "slip 2 % / 4 %": ("", "slip_left = 0.02\nslip_right = 0.04\n"),
    "w bias 5 mrad/s": ("", "w_bias_radps = 0.005\n"),
    "motor lag 60 ms": ("", "motor_lag_s = 0.06\n"),
    "delay 1 period": ("", "delay_steps = 1\n"),
    "slip + bias + lag": ("", "slip_left = 0.02\nslip_right = 0.04\nw_bias_radps = 0.005\n"
                              "motor_lag_s = 0.06\n"),
}


def _scenario(robot: str, plant: str, estimator: str, model: str, Te_s: float) -> S.Scenario:
    text = re.sub(r"(?m)^Te_s = .*$", f"Te_s = {Te_s}", S.shipped_text("exp1"))
    text = text.replace("[controller]\n", f'[controller]\nestimator = "{estimator}"\n', 1)
    text = text.replace("[robot]\n", f"[robot]\n{robot}", 1)
    if plant:
        text += "\n[plant]\n" + plant
    return S.build(tomllib.loads(text), "exp1-matrix").with_model(model)


def row(robot: str, plant: str, estimator: str, model: str, Te_s: float) -> str:
    sc = _scenario(robot, plant, estimator, model, Te_s)
    log = simulate(sc)
    m = metrics(log, sc.config, "exp1", model, sc.spec.transient_s)
    dw = np.diff(log.u[round(5.0 / Te_s):, 1])
    return (f"{m['rms_px_after_transient']:.2f} / {m['max_px_after_transient']:.2f} | "
            f"{m['violations']['image_bounds']} | {float(np.sqrt(np.mean(dw ** 2))):.3f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--te", type=float, default=0.1)
    args = parser.parse_args()
    print("| plant | model | IMC rms / max px | exits | w change rad/s "
          "| EKF rms / max px | exits | w change rad/s |")
    print("|---|---|---|---|---|---|---|---|")
    for name, (robot, plant) in ROWS.items():
        for model in ("flat", "nonlinear"):
            cells = [row(robot, plant, est, model, args.te) for est in ("none", "ekf")]
            print(f"| {name} | {model} | {cells[0]} | {cells[1]} |", flush=True)


if __name__ == "__main__":
    main()
