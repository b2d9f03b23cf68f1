"""Warp kernels: one device-agnostic source for cpu and cuda:N."""
