"""Synthetic data with exact ground truth: the renderer (:mod:`.render`), corruptions
(:mod:`.corrupt`), G1/G2/G3 datasets (:mod:`.simulate`) and 30 fps sequences (:mod:`.sequence`)."""
