"""Layer 4: the solvers: the pressure system (pressure_system.py), its KSP (pressure_ksp.py) and
active set (active_set.py) behind PressureSolver (flow.py); the Hertz network (hertz_network.py)
behind MechanicsSolver (mechanics.py) with its chain preconditioner (chain_solver.py); the matrix
machinery (fixed_pattern.py, aij_values.py, solver_options.py); the coupled step (simulation.py)."""
