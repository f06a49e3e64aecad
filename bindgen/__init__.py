"""bindgen: simulation data generation and curriculum engine for BIND policies.

Heavy optional parts (rerun, the renderer, torch) are imported lazily by the modules that
need them, so `import bindgen` stays fast and works on a machine without rerun.
"""

__version__ = "0.1.0"
