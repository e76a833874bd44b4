"""snakefly's benchmarks: each module prints its figures and the machine; `python -m benchmarks` runs all."""
