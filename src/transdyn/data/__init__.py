"""The data side of the benchmark: the finger and its emulator, the recordings
(emulated, downloaded or copied), the CAD twin, the splits and the eq. (1) windows."""
