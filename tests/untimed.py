"""validate's budget for the tests whose verdict is the arithmetic's. validation.budget is
wall-clock time (checks stop at their share of it), so on a loaded machine, or beside
another pytest-xdist worker, a check could be cut short and the verdict change with the
load. Tests not about the budget pass this one (11 days); the budget's own tests use 1e-6 s,
which no compile or check meets on any machine."""

BUDGET = 1.0e6
