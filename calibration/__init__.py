"""Self-calibration of the noise models from the observations alone (issue 22): `calibrate`.

A package of its own (fleetloc.calibration) because it sits above both layers it uses: the
datasets' readers (the problem) and the estimator's frame alignment and pose arithmetic (the solve);
tools and transports may import it."""
