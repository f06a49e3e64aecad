# Sourced at the start of a device work call (see stage.sh): installs the staged site once per warm machine,
# unpacks a carried kernel cache, and sets the environment; defines packcache (cache back to $OUT).
mkdir -p /tmp/stage /tmp/sc /root/.cache
[ -f .device/p2/sitepart.01 ] && cp .device/p2/sitepart.01 /tmp/stage/
if [ ! -d /tmp/site/warp ]; then
  cat /tmp/stage/sitepart.* | xz -d -T0 | tar -C /tmp -x && mv /tmp/site312 /tmp/site || { echo "INSTALL FAILED"; ls -la /tmp/stage; }
fi
# A cache built on the CPU (prebuild.sh) holds sm_90 cubins; Warp picks PTX when the driver is newer than its
# toolkit, so every Python process on the device asks for cubins.
printf 'try:\n    import warp.config as _c\n    _c.cuda_output = "cubin"\nexcept Exception:\n    pass\n' > /tmp/sc/sitecustomize.py
# The cache may come in parts (each call carries at most 64 MiB): .device/cache/*.tgz with this call, and any
# .device/cache1/*.tgz that call 1 copied into /tmp/stage beside the site's first part.
if [ ! -f /tmp/cache_in ]; then
  for t in .device/cache/*.tgz /tmp/stage/*.tgz; do [ -f "$t" ] && tar -C /root/.cache -xzf "$t"; done
  touch /tmp/cache_in
fi
export PYTHONPATH=/tmp/sc:/tmp/site:$PWD PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,driver_version,memory.used,memory.total --format=csv,noheader
# (the tiled scorer's cubins, ~80 MB, are built here by prebuild_tiled.py and carried in, so they stay out)
packcache() { tar -C /root/.cache --exclude='*__tiled_*' -czf "$OUT/warpcache.tgz" warp 2>/dev/null; }
