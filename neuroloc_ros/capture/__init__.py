"""`neuroloc capture`: camera poses from the images alone, by structure from motion (pycolmap).

One module per stage: `frames` (a folder of images, a video file or a bag's image topic, every Nth
frame, into the dataset's images/), `sfm` (COLMAP's SIFT features, matching, incremental mapping and
bundle adjustment through pycolmap), `scale` (a Sim(3) alignment of the camera centres to a metric
source, or a measured distance between two images), `write` (the dataset: COLMAP's model in
sparse/0, nerfstudio's transforms.json, capture.json; written beside and renamed into place), and
`cli` (the command).
"""
