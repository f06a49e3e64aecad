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
# torch.compile's caches (inductor's FX-graph cache with its bundled Triton kernels, Triton's own) under /root/.cache
# too, so a carried inductor.tgz (packcache's, saved in .device/cache1/) unpacks beside the Warp cache and a cell's
# step compiles from it: 133 s for the first 50 steps of each of six cells compiling at once (H200, 2026-12-23).
export TORCHINDUCTOR_CACHE_DIR=/root/.cache/torchinductor TRITON_CACHE_DIR=/root/.cache/triton
nvidia-smi --query-gpu=name,driver_version,memory.used,memory.total --format=csv,noheader
# (the tiled scorer's cubins, ~80 MB, are built here by prebuild_tiled.py and carried in, so they stay out)
# torch's caches come back as inductor.tgz when under 16 MiB (a file's limit back; call 1 carries it in .device/cache1).
packcache() {
  # PACK_WARP=0: the carried Warp cache is current (no kernel changed), leave its 12 MB of $OUT to checkpoints
  [ "${PACK_WARP:-1}" = 0 ] || tar -C /root/.cache --exclude='*__tiled_*' -czf "$OUT/warpcache.tgz" warp 2>/dev/null
  tar -C /root/.cache -czf "$OUT/inductor.tgz" $(cd /root/.cache && ls -d torchinductor triton 2>/dev/null) 2>/dev/null
  if [ "$(stat -c %s "$OUT/inductor.tgz" 2>/dev/null || echo 0)" -gt $((16 << 20)) ]; then
    echo "inductor cache $(du -h "$OUT/inductor.tgz" | cut -f1): too large to come back"; rm -f "$OUT/inductor.tgz"
  fi
}
