// tests/cuda_emulation: emulation.h (force-included) stands in for this CUDA header.
#pragma once
