"""The pipeline's services (one module each), its graph and the `vbt` command line."""

import os

# One BLAS thread per process, set before numpy is first imported (a user's own setting wins):
# numpy's OpenBLAS otherwise starts a thread per core whose spin-waiting doubles a service's CPU
# (the simulated camera: 53 ms of CPU for 27 ms of wall a frame, 26 ms with one thread) and takes
# the other core from the other services of a 2-core machine. Torch and OpenCV have their own
# thread settings (``threads`` in the sensor's and the segmenter's tables).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
