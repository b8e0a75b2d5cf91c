"""ODIN: the learned, overlap-aware, diffusion-denoised pairwise matcher (paper, section "Overlap and
Diffusion-based Registration").

Modules, in the order the data flows through them:

* :mod:`engine.odin.pyramid`: multi-level voxel subsampling, neighbour lists, superpoint patches;
* :mod:`engine.odin.kpconv`: KPConv layers and the KPConv-FPN backbone;
* :mod:`engine.odin.attention`: geometric structure embedding, geometric self-attention, cross-attention,
  explicit one-way attention, the two attention streams and their correlation map;
* :mod:`engine.odin.diffusion`: the diffusion denoiser of the superpoint correlation matrix;
* :mod:`engine.odin.matching`: superpoint matching, Sinkhorn point matching, local-to-global registration;
* :mod:`engine.odin.overlap`: overlap reintegration (anchor masks from an estimated pose);
* :mod:`engine.odin.losses`: ground truth (patch overlaps, point matches) and the training losses;
* :mod:`engine.odin.model`: the whole network, training forward pass and inference;
* :mod:`engine.odin.weights`: saving and loading weights (shipped under ``assets/odin/``);
* :mod:`engine.odin.data`: the training data recipe (synthetic scenes, self-supervised crops of real scans);
* :mod:`engine.odin.train`: the training command.

The matcher that the pairwise stage calls is :func:`engine.matching.odin_matcher.register_pair`.
"""
