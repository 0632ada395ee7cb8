"""Independent high-precision references for the physics tests (scipy only, no `sim` imports).

`two_disk_ode` integrates docs/model.md's contact law for a handful of disks with an adaptive
8th-order Runge-Kutta method, treating every switch of the piecewise-smooth force law (contact
onset and end, the `min()` in the transverse force, sign changes) as an event, so that each
integration segment has a smooth right-hand side.
"""
