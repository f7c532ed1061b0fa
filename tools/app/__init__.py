"""fleetloc's application layer: what a command does, as functions that load, run and score and
return frozen dataclasses, printing and writing nothing (the command modules of tools/ format,
print and write their results; other programs and the tests call these directly).

It lives under tools/ because an application run composes every layer: a source from datasets/,
the methods of estimator/, the metrics and, for the server's logs, transports/. estimator/ holds
the pure estimation a run calls (estimator.replay), so it does not depend on the data layer.
"""
