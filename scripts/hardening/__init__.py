"""hardening: the speed and robustness tools of issue 7.

- ``bench``   ``scripts/bench``: bare ONNX Runtime inference, the whole frame-to-MAVLink-bytes
              step of ``follower``, and the authors' style Python stack (OpenCV DNN, numpy, a
              small Kalman filter), side by side on the same clip; peak RSS of ``follower fly``;
              multiply-adds per second against the core's peak.
- ``faults``  ``scripts/faults``: fault injection against ``follower fly`` from the autopilot's
              side (frame stalls, corrupt and truncated frames, link drop, autopilot reboot,
              random bytes, a NaN model, a full disk, SIGTERM), with a table of reactions.
- ``soak``    ``scripts/soak``: an hour of simulated flight, faster than real time (RSS over
              time, frames lost, gaps in frame time), or ``--realtime --minutes 10``: frames
              paced by the wall clock, the longest setpoint gap in wall-clock time; both write
              their figures with provenance to benches/soak/.
"""
