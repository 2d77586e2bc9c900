"""Experiments beside the benchmark: the emulator ablation (`transdyn emulator-ablation`)."""
