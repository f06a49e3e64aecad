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
if [ -f .device/cache/warpcache.tgz ] && [ ! -f /tmp/cache_in ]; then
  tar -C /root/.cache -xzf .device/cache/warpcache.tgz && touch /tmp/cache_in
fi
export PYTHONPATH=/tmp/sc:/tmp/site:$PWD PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,driver_version,memory.used,memory.total --format=csv,noheader
packcache() { tar -C /root/.cache -czf "$OUT/warpcache.tgz" warp 2>/dev/null; }
