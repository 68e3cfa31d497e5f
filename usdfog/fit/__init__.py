"""Fitting: the GL-free problem (problem.py, objective.py), the trial evaluator that owns the ray caster
(evaluator.py, trials.py), the parameters (params.py), the start (scan.py), the optimisers
(optimize.py), the determinacy checks (determinacy.py) and the fit that runs them (solve.py)."""
