"""Layer 0, utilities with no physics: the config schema's field types and ConfigError, atomic
file output, progress lines, interrupt handling, the compilation cache, timing, and the small
XLA helpers (lanes) that the physics and the rollout share. Imports nothing else of fatjax."""
