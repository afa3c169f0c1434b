"""Layer 3, the simulation: the static time grid (grid), the Runge-Kutta tableaus (integrator),
the tracking metrics (metrics) and the differentiable closed-loop rollout (rollout), the single
jit boundary of one scenario."""
