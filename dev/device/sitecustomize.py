import os

if os.environ.get("PREBUILD_CUDA") == "1":  # see prebuild.sh
    import prebuild_hook  # noqa: F401
