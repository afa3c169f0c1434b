"""Layer 6, studies built on runs: Monte Carlo sweeps (sweep), the paper's reproduction
(reproduce, paper, plots_compare), the scaling claim (scaling), the benchmark and its peers
(bench, peers), figures (plots) and the independent numpy implementation (baselines)."""
