"""crguard.estimators — contact estimators on the batched segment model (docs/model.md §§8–11).

Sensed modal coefficients q (1/m) and capstan torques τ (N·m) in; generalized contact forces
(N·m²), detections, contact forces (N, local disk frame) and disks out. Importing this package
imports nothing else: use ``crguard.estimators.registry`` to resolve estimators by name
(``gmo``, ``jfd`` and any plugin registered under the entry-point group
``crguard.estimators``), or import the modules directly. See docs/estimators.md.
"""
