"""A pure computer-vision library: numpy arrays in, numpy arrays out.

One module per pipeline stage, each with a small frozen config dataclass:

- ``decode``: bytes -> grayscale image at a bounded size (header checks first)
- ``features``: image -> SIFT keypoints and descriptors; RootSIFT
- ``vocabulary``: descriptors -> visual words (faiss k-means) and quantization
- ``bow``: word lists -> tf-idf vectors and an inverted-file index with cosine scoring
- ``verify``: descriptor matching and RANSAC homography inlier counts

Nothing here imports the database, the web framework or the service layer.
"""
