"""Layer 3: the physics as functions of arrays: pore-scale flow laws (pore_scale.py), saturation,
time step and trapping (invasion.py), the grain contact law and pore-pressure load (contact.py),
pattern measures (patterns.py)."""
