"""BIND policy models and torch ops."""
