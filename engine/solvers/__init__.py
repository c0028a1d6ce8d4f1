"""Contact solvers; what a solver sees and must leave is docs/SOLVER-INTERFACE.md."""
