"""Self-calibration of the noise models from the observations alone: `engine.calibrate`.

It sits in tools/, beside the application layer (tools/app) and the studies (tools/experiments),
because it uses both layers below: the datasets' readers (the problem) and the estimator's frame
alignment and pose arithmetic (the solve); the estimator imports only factors (docs/architecture.md §2)."""
