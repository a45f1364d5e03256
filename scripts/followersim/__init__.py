"""followersim: the closed-loop simulator and accuracy benchmark of "follower" (issue 5).

It runs the real ``follower fly`` binary, unchanged, against a simulated leader, camera and
autopilot, in lockstep on the frame clock, and measures what the paper measured with motion
capture: track error and localisation error, in centimetres.

Module map (each module's docstring says more):

- ``scenario``   the TOML scenario format (documented in ``scripts/scenarios/README.md``),
                 parsed strictly into typed dataclasses;
- ``geometry``   frames and rotations (world NED, body FRD, camera), shared by everything below;
- ``leader``     scripted leader paths: hover, vertical circle, pyramid, waypoints, random;
- ``dynamics``   the follower airframe: velocity tracking with a first-order lag, acceleration
                 limit, wind and position noise;
- ``autopilot``  a PX4-like autopilot over MAVLink: heartbeat, OFFBOARD after > 1 s of
                 setpoint stream, COM_OF_LOSS_T failsafe, frame 8 only, scripted pilot switches;
- ``scene``      the camera: backgrounds (laboratory video or photographs on a wall), clutter
                 (the training kinds and kinds training never saw), the leader (greenscreen
                 cut-outs or the procedural renderer), sensor noise;
- ``y4m``        a minimal Y4M writer (mono) and reader (mono, 4:2:0, 4:4:4 planes);
- ``binary``     finding, configuring and launching ``follower fly``;
- ``oracle``     an in-process stand-in controller that uses ground truth: the "floor" of the
                 benchmark (airframe and control law alone) and the simulator's own tests;
- ``ideal``      exact segmentation for the real binary (flat background, dark leader, a
                 threshold "model"): what range from area, the filter and the control cost;
- ``runner``     the lockstep loop that wires all of it together;
- ``metrics``    per-scenario figures (track error, localisation error, detection rate, false
                 locks, chatter, reacquisition time);
- ``plots``      figures like the paper's Fig. 9;
- ``bench``      the benchmark over every scenario, Siamese model against the w_s = 0 baseline;
- ``record``     records the bundled sample flight (procedural quadcopter only);
- ``demo_report``  the demo's report: detection rate and localisation error of a replay against
                 its truth, an animated GIF, a contact sheet and a position plot (no torch).

Entry points: ``scripts/sim`` (one scenario) and ``scripts/bench_sim`` (all scenarios, both
models); both are thin wrappers around ``python -m followersim``.
"""

__all__ = ["__version__"]
__version__ = "0.1.0"
