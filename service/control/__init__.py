"""The control core: the servo loop, the two control laws, the estimator, the backlash
compensation and the motion calibration, the safety layer (governor, monitors), the
operating-state machine and their compiled kernels.

It knows the ActuatorLink, Tracker, Clock and TelemetrySink protocols and nothing of files,
HTTP, Rerun or the rest of ``service`` (docs/architecture.md; enforced by
tests/test_layering.py)."""
