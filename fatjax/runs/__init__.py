"""Layer 5, running scenarios: one scenario to numpy results (simulate), batches of scenarios
under vmap and across devices, and fatjax.replace (batch), and memory estimates made before any
work (memory)."""
