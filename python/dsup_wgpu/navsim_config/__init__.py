"""Hydra configs for NAVSIM: ``agent/dsup_wgpu.yaml``, found through
``hydra.searchpath=[pkg://navsim.planning.script.config.common,pkg://dsup_wgpu.navsim_config]``."""
