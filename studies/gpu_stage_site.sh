#!/usr/bin/env bash
# Repack the wheel bundle of ../shared/gpu/stage-wheels.sh (.gpu/p0..pN) as one xz tarball of the
# installed site, split in 55 MB parts under .gpu2/qN (a part travels with the ~8 MB tree: 64 MiB a call): warp-lang 1.19.0 + meshio + the dask wheels are
# 148 MiB of wheels (three uploads of at most 64 MiB) but 101 MB as xz (two), and a call that delivers
# a part costs a machine start's worth of risk. On the device: one call per part with carry
# [".gpu2/qN"] and `bash .gpu2/qN/take.sh`; the call with the last part unpacks into /tmp/site.
# Takes ~4 min on 2 cores (xz -9). Add /.gpu2/ to .git/info/exclude.
set -euo pipefail
root=$(git rev-parse --show-toplevel); cd "$root"
work=$(mktemp -d); trap 'rm -rf "$work"' EXIT
cat $(ls .gpu/p*/part.* | sort -t. -k3 -n) | tar -C "$work" -xf -  # .gpu/pN/part.N: by N
python3 -m pip install -q --no-index --no-deps --no-compile --target "$work/site" "$work"/wheels/*.whl
rm -rf "$work/site/warp/examples" "$work/site/warp/tests" "$work/site/bin"  # nothing imports them
tar -C "$work/site" -cf - . | xz -T2 -9 > "$work/site.tar.xz"
sum=$(sha256sum "$work/site.tar.xz" | cut -c1-16)
rm -rf .gpu2 && mkdir -p .gpu2
split -b 55000000 -d -a 1 "$work/site.tar.xz" "$work/gs.part."
n=$(ls "$work"/gs.part.* | wc -l)
for p in "$work"/gs.part.*; do
  i=${p##*.}; mkdir -p .gpu2/q$i; mv "$p" .gpu2/q$i/
  cat > .gpu2/q$i/take.sh <<TAKE
#!/usr/bin/env bash
# part $i of $n of an xz tarball of the installed site (studies/gpu_stage_site.sh)
set -euo pipefail
here=\$(cd "\$(dirname "\$0")" && pwd)
store=/root/.gpu-parts/xz-$sum; mkdir -p "\$store"; cp "\$here/gs.part.$i" "\$store/"
if [ -f /tmp/site/.xz-$sum ]; then echo "site already in /tmp/site"; exit 0; fi
have=\$(ls "\$store" | grep -c '^gs\.part\.' || true)
if [ "\$have" -lt $n ]; then echo "part $i stored; \$have of $n"; exit 0; fi
mkdir -p /tmp/site
for j in \$(seq 0 $((n - 1))); do cat "\$store/gs.part.\$j"; done | python3 -c "import lzma, sys, tarfile; tarfile.open(fileobj=lzma.open(sys.stdin.buffer), mode='r|').extractall('/tmp/site')"
touch /tmp/site/.xz-$sum; echo "site unpacked into /tmp/site"
TAKE
  chmod +x .gpu2/q$i/take.sh
done
du -sh .gpu2/*
