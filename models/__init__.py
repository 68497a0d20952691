"""The robot's models: the frozen CNN backbone, the visual vocabulary, depth cells, the neural topic model, onboard export."""

__all__ = ["backbone", "cell_counts", "cells", "device", "export", "lda", "onboard", "photometric", "sparse_em", "topic_colours",
           "topic_model", "vocabulary", "words"]
