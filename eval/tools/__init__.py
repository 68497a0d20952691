"""Commands over the library: the experiment and the demo, fusion tuning, model ablation, fusion diagnosis, the robustness sweep, the word shift."""

__all__ = ["ablate_model", "demo", "diagnose_fusion", "experiment", "results_tables", "robustness", "shoal_map", "tune_fusion",
           "word_shift"]
