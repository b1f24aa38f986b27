"""Callbacks that log analysis to TensorBoard while a black-box algorithm learns."""
