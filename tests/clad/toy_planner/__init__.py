"""A sixth planner in its own folder, outside ``clad/``: added by one registry line alone
(``clad.planners.register("toy", "toy_planner.planner:ToyPlanner")``; tests/clad/test_planners.py)."""
