"""Structure from motion: from uncalibrated photographs to cameras and a sparse point cloud.

The stages, one module each, in the order a run takes them:

- ``features``: SIFT keypoints with RootSIFT descriptors (OpenCV), the contrast threshold chosen from the images;
- ``matching``: which pairs to match, and the descriptor matching kernel (Lowe ratio + mutual check);
- ``tracks``: geometric verification (the project's F / E RANSAC), the view graph, tracks by union-find;
- ``incremental``: initial pair, PnP registration, triangulation, filtering, merging of partial models;
- ``bundle``: sparse Levenberg-Marquardt bundle adjustment (Schur complement), residuals and Jacobians by a kernel;
- ``factorization``: Tomasi-Kanade affine factorization with the metric upgrade;
- ``alignment``: similarity alignment of two camera sets and the camera error figures;
- ``reconstruction``: the :class:`Reconstruction` result every stage fills in, and the scene folder it writes.

This package is named for the whole method so that ``ibmgpu.sfm`` can be the function that runs it.
"""
