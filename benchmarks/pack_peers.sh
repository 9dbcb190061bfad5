#!/usr/bin/env bash
# Packs the peers that benchmarks/peers.py compares against for a GPU machine with no network (x86-64, Python 3.12):
#   bash benchmarks/pack_peers.sh <GaussianFormer checkout, or its git directory> [OUT (default .peers)]
# OUT/gf  the three op folders of the checkout (model/head/localagg, model/head/localagg_prob,
#         model/encoder/gaussian_encoder/ops), sources only: build them there (benchmarks/build_peers.sh OUT/gf)
# OUT/sp  spconv-cu126 2.3.8 and cumm-cu126 0.7.11 unzipped and repacked with xz (~45 MB, the wheels are ~97 MB),
#         the pure-Python packages they and spconv-triton 1.0.0 need, as wheels, and install.sh, which unpacks them
#         into a folder there:  . OUT/sp/install.sh /tmp/peers_site   (it exports PYTHONPATH)
# benchmarks/device_run.sh does both when given PEERS=OUT (.peers is git-ignored).
set -euo pipefail
src=${1:?usage: pack_peers.sh <GaussianFormer checkout or git directory> [OUT]}
out=${2:-.peers}
folders=(model/head/localagg model/head/localagg_prob model/encoder/gaussian_encoder/ops)
# checked before anything under OUT is replaced
if [ -f "$src/${folders[0]}/setup.py" ]; then
  copy() { (cd "$src" && tar -cf - "${folders[@]}"); }
elif git --git-dir="$src" rev-parse -q --verify HEAD > /dev/null 2>&1; then
  copy() { git --git-dir="$src" archive HEAD "${folders[@]}"; }
else
  echo "$src is neither a GaussianFormer checkout nor a git directory holding one" >&2; exit 2
fi
rm -rf "$out/gf" && mkdir -p "$out/gf"
copy | tar -x -C "$out/gf"
echo "GaussianFormer's op folders: $(du -sh "$out/gf" | cut -f1)"
dl=(python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp
    --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64)
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
"${dl[@]}" -d "$work/big" spconv-cu126==2.3.8 cumm-cu126==0.7.11
# what spconv, cumm and spconv-triton import besides numpy, sympy and torch (there already), one version each
"${dl[@]}" --platform any -d "$work/py" pccm ccimport pybind11 fire termcolor lark portalocker requests urllib3 idna \
  charset_normalizer certifi ninja spconv-triton==1.0.0
mkdir -p "$work/site"
for w in "$work"/big/*.whl; do (cd "$work/site" && unzip -q -o "$w"); done
rm -rf "$out/sp" && mkdir -p "$out/sp"
tar -cf - -C "$work/site" . | xz -6 -T0 > "$out/sp/site.tar.xz"
cp -r "$work/py" "$out/sp/py"
cat > "$out/sp/install.sh" <<'EOF'
# . install.sh DIR: unpacks spconv, cumm and the wheels beside this script into DIR and puts DIR on PYTHONPATH
here=$(dirname "${BASH_SOURCE[0]}")
dest=${1:?usage: . install.sh DIR}
mkdir -p "$dest"
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$dest" "$here"/py/*.whl \
  && xz -dc -T0 "$here/site.tar.xz" | tar -x -C "$dest" \
  && export PYTHONPATH=$dest${PYTHONPATH:+:$PYTHONPATH} \
  || echo "could not unpack the peers' packages into $dest" >&2
EOF
echo "spconv, cumm and their needs: $(du -sh "$out/sp" | cut -f1) in $out/sp"
