"""Layer 3, the simulation: the static time grid (grid), the Runge-Kutta tableaus (integrator),
the tracking metrics (metrics), the rollout's types (types), the closed loop both formulations
share (loop), the straightforward formulation (reference), the fast one (fast, with its scalar-code
helpers in scalar) and the differentiable rollout (rollout: dispatch, custom_jvp, the single jit
boundary of one scenario)."""
