"""Robot bus: frame codec, bus-time model and python-can transports."""
