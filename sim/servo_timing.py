"""The servo loop's timing against franky-sim (``python -m sim.servo_timing [--runs N]``): N runs of
the end-to-end scene (:mod:`sim.franka_scene`: the FR3 5.2 cm and 20 deg from a taught goal, the
rig's views rendered from its measured joints, ``stereo6d servo --method 6d`` at 30 Hz through
franky), each from the start pose, one server for all. Prints one JSON object per run (the time to
converge, the final pose error against the ground truth, and the loop's timing from summary.json)
and then the ranges over the runs. Wall-clock figures: they depend on the machine and its load.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from stereo6d.cli import main as stereo6d_main
from stereo6d.robots import connect

from sim.franka_scene import build_scene, franky_sim_server, pose_error, servo_args, teach_goal


def run_once(address: str, folder: Path) -> dict:
    """One run in ``folder``: the scene, the goal, ``stereo6d servo``; its figures."""
    scene = build_scene(address, folder)
    goal = teach_goal(scene, scene.q_goal, folder)
    code = stereo6d_main(servo_args(scene, goal, address, folder / "session", "--duration", "60"))
    summary = json.loads((folder / "session" / "summary.json").read_text())
    driver = connect(f"franka:{address}")
    try:
        q = driver.joint_state().q
    finally:
        driver.close()
    position_m, rotation_deg = pose_error(scene.arm, q, scene.T_b_goal)
    t = summary["timing"]
    return {"exit": code, "status": summary["status"], "duration_s": summary["duration_s"], "steps": summary["steps"],
            "position_error_mm": 1e3 * position_m, "rotation_error_deg": rotation_deg,
            "period_jitter_ms": t["period_jitter_ms"], "skipped_commands": t["skipped_commands"],
            "late_frames": t["late_frames"], "frames": t["frames"], "frame_rate_hz": t["frame_rate_hz"],
            "frame_age_ms": t["frame_age_ms"]}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=3)
    args = parser.parse_args(argv)
    runs = []
    with franky_sim_server() as server, tempfile.TemporaryDirectory() as tmp:
        for k in range(args.runs):
            folder = Path(tmp) / f"run_{k}"
            folder.mkdir()
            runs.append(run_once(server.address, folder))
            print(json.dumps(runs[-1]), flush=True)

    def span(get):
        values = [get(r) for r in runs]
        return [min(values), max(values)]

    print(json.dumps({"runs": len(runs), "converged": sum(r["status"] == "converged" for r in runs),
                      "duration_s": span(lambda r: r["duration_s"]),
                      "position_error_mm": span(lambda r: r["position_error_mm"]),
                      "rotation_error_deg": span(lambda r: r["rotation_error_deg"]),
                      "jitter_p50_ms": span(lambda r: r["period_jitter_ms"]["p50"]),
                      "jitter_p99_ms": span(lambda r: r["period_jitter_ms"]["p99"]),
                      "jitter_max_ms": span(lambda r: r["period_jitter_ms"]["max"]),
                      "skipped_commands": span(lambda r: r["skipped_commands"]),
                      "late_frames": span(lambda r: r["late_frames"]), "frames": span(lambda r: r["frames"]),
                      "frame_rate_hz": span(lambda r: r["frame_rate_hz"]),
                      "frame_age_p50_ms": span(lambda r: r["frame_age_ms"]["p50"]),
                      "frame_age_p99_ms": span(lambda r: r["frame_age_ms"]["p99"])}))


if __name__ == "__main__":
    main()
