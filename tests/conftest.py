import os

# Tests must not be slowed down by torch or OpenCV grabbing more threads than the machine has.
os.environ.setdefault("OMP_NUM_THREADS", "2")
