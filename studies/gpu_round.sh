#!/usr/bin/env bash
# Every GPU study of studies/ in one device call, from a committed tree (device time is scarce:
# a machine stays warm ~30 s between calls, so stage once and run everything here).
#
# Here (with gmsh), once:
#   bash ../shared/gpu/stage-wheels.sh warp-lang==1.19.0 meshio      # -> .gpu/p0 .. p2
#   python3 studies/lab_ucs/lab_ucs.py --write-mesh .gpu_meshes/ucs_lab.vtu
#   python3 studies/speed_error/speed_error.py --mesh-only            # .gpu_meshes/speed_error
#   python3 studies/stability/stability.py --write-meshes             # .gpu_meshes/stability
#   python3 studies/batch_eval/batch_eval.py --write-meshes           # .gpu_meshes/batch
#   python3 studies/batch_eval/batch_eval.py --write-meshes --element-size 0.001   # batch20 (issue 20 item 4)
#   rm -rf .gpu_run && mkdir .gpu_run && git archive HEAD > .gpu_run/src.tar && git rev-parse --short HEAD > .gpu_run/commit
#   cp -r studies/gpu_round.sh .gpu_meshes/* .gpu_run/                # /.gpu_run/ in .git/info/exclude
# and for the parts added in session 9 (the dask wheels: add dask==2026.8.0 distributed==2026.8.0
# dask-jobqueue==0.9.0 partd locket tornado zict tblib dask-cuda==26.10.0 rapids-dask-dependency==26.10.0
# to the stage-wheels line; the image has pandas, pyarrow, cuda-core):
#   python3 studies/seed_scatter/run.py --seeds 8 --fill-mesh-cache .gpu_run/meshcache    # seeds, bdload (10 MB)
#   bash studies/gpu_stage_base.sh                # benchab's base (f9456d9 + its harness fix), labab's (e803269)
#   python3 studies/calibration_lab/run.py mortar --fill-mesh-cache .gpu_run/meshcache       # calib (and granite)
# The upload limit is 64 MiB a call (tree + carried paths): a 56 MiB wheel part leaves ~4 MiB, so
# .gpu_run travels with the smallest part. Fewer calls: `bash studies/gpu_stage_site.sh` repacks the
# parts as an xz'd site in two (.gpu2/q0 55 MB, q1 46 MB + .gpu_run: with the 8 MB tree that leaves ~13 MB, so
# the meshes of the long parts (meshcache, batch, ucs_lab.vtu: ~12 MB) wait for a third call, carry [".gpu_run"] alone); then
#   bash .gpu2/q0/take.sh  (carry [".gpu2/q0"]),  bash .gpu2/q1/take.sh && bash .gpu_run/gpu_round.sh ...
# Then one `run` per wheel part (carry [".gpu/pN"], `bash .gpu/pN/take.sh`), the last one as
#   bash .gpu/p2/take.sh && bash .gpu_run/gpu_round.sh 560 [PARTS]   (carry [".gpu/p2", ".gpu_run"])
# Calls that finished (session 14, one H200): q0 (0.2 s), q1 + daskcuda,benchab,tests (116 s), fused,lab (92 s),
# fused,calplan,batch20 (138 s); the next, calib alone with a 575 s cap, was taken back before it finished, as
# the two ~470 s rounds of sessions 12 and 13 were. So keep every call short (< ~250 s: D and the parts' caps
# below it) and let calib resume across calls (its simulation cache comes back in results.tgz: copy
# $R/calib/<m> back into .gpu_run/calib/<m> before the next call). benchab's base is f9456d9 with its harness's
# contact_hooks call given dt (8669366's one-line fix; the engine as it was): `bash studies/gpu_stage_base.sh`.
# Session 15 (one H100, started first try): q0; q1 + daskcuda,benchab (125 s); seeds,tests with the extras
# (235 s: UCS done, BD cut); calib twice (236 s each: the tensile search, then one compressive round of
# 183 s); batch20,lab (BATCHPROFILE=1 BATCHKS=1,8; 139 s); labab,lab LABDET=1 (the deterministic constant
# run does not fit after labab); lab LABDET=1 LABLOADING=two_speed (120 s), then =constant (176 s; LABCAP
# ~220 lets its breakdown finish). LABPROFILE=1 runs lab_ucs --profile (the contact/... parts of a chunk).
# Part tests needs the mesh cache (.gpu_run_extra/meshcache has test_energy's and test_graphs' meshes since
# session 14; without it those four tests fail for want of gmsh), so run it in a call that carries the extras;
# since session 16 it also runs test_broad_phase (the device-side active set on CUDA) and the HostMirror test
# (pinned reads; its UCS mesh: WARPFDEM_MESH_CACHE=.gpu_run_extra/meshcache pytest tests/test_lab.py -k host_mirror).
# Session 16 (no GPU time) moved the active set onto the device, a row's reads into pinned buffers (one
# wait), and a re-detection's sorts to the listed couples, and made CUDA's contact step one launch
# (contact_pass): part redetect times those parts (K = 1, 8 at 1 mm, needs .gpu_meshes/batch from
# batch_eval --write-meshes --element-size 0.001) beside the lab base's engine. The next round, with the
# bases staged as `bash studies/gpu_stage_base.sh 6981ab3 6981ab3` (the tree before session 16):
#   q0; q1 + daskcuda,benchab (ABCAP=100; contact_pass against the three launches, fractured and intact);
#   redetect,labab,lab (LABPROFILE=1; the lab UCS beside 6981ab3); lab LABLOADING=constant,constant:b=8;
#   batch20 (BATCHKS=1,8 BATCHPROFILE=1, then BATCHBREAK=8); tests; calib, resumed across calls.
# Session 17 (one H200; 1 800 s of device time): q0; q1 + lab (LABLOADING=two_speed LABPROFILE=1, 53 s); with
# the extras: labab,redetect,lab (87 s); then calib four times (233, 204, 390, 291 s), each on a fresh machine
# (released ~30 s after a call) and so each after its own q0 call. What fits one call with q1 (64 MiB): the
# tree, .gpu_run without base.tar / labbase.tar / the seeds' meshes (src.tar, gpu_round.sh, calib/<m>/cache
# only: the sims' folders are not needed to resume), and the calibration's meshes alone
# (`python3 studies/calibration_lab/run.py mortar --fill-mesh-cache .gpu_mc`, 1.7 MB) carried with q0 and
# copied to /root/mc there, then `cp -r /root/mc/* .gpu_run/meshcache/` in the q1 call. The next round:
# calib resumed from studies/calibration_lab/results/nvidia-h200-2026-12-25-68e8f27-ba1a540-mortar-partial/cache
# (copy it to .gpu_run/calib/mortar/cache; the tensile and compressive searches come back cached; the friction
# round's biaxial runs do not, their keys now carry stop_past_peak_strain and the censor cap), with D ~380 (a
# friction batch of 8 took 129 s before those); then lab LABLOADING=constant,constant:b=8, batch20, tests.
# Session 18 (no GPU time) ran the 1 mm convergence step ahead on the CPU (studies/calibration_lab README,
# session 18): the mortar's BD rises 20-25 % from 1 to 0.67 mm (three seeds), so the 1 mm calib will end
# mesh-dependent; it is still worth resuming for the friction round's timing (the target's bound), but
# a passing calibration wants h = 0.67 mm checked at 0.5 mm (dry run: ~4 280 s a pass at most, one seed).
# Session 19 (one H200, 1 800 s; 3 min lost to a start that failed): q0 (tree + q0 only: .gpu_mc, 1.8 MB, now
# goes with q1, and src.tar leaves out studies/*/results: `git ls-files | grep -v '^studies/[^/]*/results/' |
# tar -cf .gpu_run/src.tar -T -`, 2.8 MB); q1 + tests,prune (248 s); calib 452, 505, 19, 205 s back to back on
# the same warm machine (its /tmp/res/calib/<m> carries the cache from call to call; no copying back). The 19 s
# call ended on a checkpoint whose run.h5 this script's tidy-up had removed (fixed: 9caf10a). The next round:
# calib from studies/calibration_lab/results/nvidia-h200-2026-12-25-34e1960-mortar-partial/cache (its second
# loop's friction rounds, now batched by test (67fc78c), its verification and the convergence step: ~700-900 s);
# then a K = 8 friction batch profiled (what a 205 us batch step is made of); lab (target 1), batch20.
# PARTS: a comma list of daskcuda, benchab, labab, redetect, fused, seeds, bdload, bench, bench6, disc6, frac6, split, splitin, variants, lab, notw, small, tests, batch, batch20,
# lprog, det, stab, stab2, contact, se, calplan, calib
# (default: all but bench6, disc6, frac6, split, splitin, variants and stab2: short forms, the float32 disc rows
# and the contact side studies).
# Results come back as $OUT/results.tgz (+ log.txt); unpack into the studies' results/ folders.
set -u
D=${1:-560}  # seconds: every step is cut to what is left of this
PARTS=",${2:-bench,lab,notw,small,tests,batch,det,stab,contact,se},"
rm -rf /tmp/src && mkdir -p /tmp/src && tar -xf .gpu_run/src.tar -C /tmp/src && cp -r .gpu_run /tmp/src/.gpu_meshes && cd /tmp/src
export PYTHONPATH=/tmp/site PYTHONUNBUFFERED=1 BENCH_GIT_COMMIT=$(cat .gpu_meshes/commit)
L=$OUT/log.txt
R=/tmp/res; mkdir -p $R
T0=$(date +%s)
el() { echo "[$(( $(date +%s) - T0 )) s] $*" >>$L; tar -C /tmp -czf $OUT/results.tgz res; }
cap() { local l=$(( D - ($(date +%s) - T0) )); [ $l -gt $1 ] && l=$1; [ $l -lt 5 ] && l=1; echo $l; }
want() { [[ $PARTS == *",$1,"* ]]; }
python3 -m pip install -q --no-index --no-deps --no-build-isolation --target /tmp/site --upgrade . >>$L 2>&1
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv >>$L 2>&1
# gmsh's output for the generated specimens (seed_scatter/run.py --fill-mesh-cache, lab meshes): no gmsh here
export WARPFDEM_MESH_CACHE=/tmp/src/.gpu_meshes/meshcache
if want daskcuda; then el "== dask, distributed, dask-cuda"
  python3 -c "import dask, distributed, dask_cuda; from dask_cuda import LocalCUDACluster; print('dask', dask.__version__, 'distributed', distributed.__version__, 'dask-cuda', dask_cuda.__version__)" >>$L 2>&1; fi
if want benchab; then el "== bench_core A/B on CUDA: the base tree (.gpu_run/base.tar, its commit in base_commit) against this one"
  rm -rf /tmp/base && mkdir -p /tmp/base && tar -xf .gpu_meshes/base.tar -C /tmp/base
  python3 -m pip install -q --no-index --no-deps --no-build-isolation --target /tmp/site_base /tmp/base >>$L 2>&1
  for i in $(seq ${ABROUNDS:-1}); do
    (cd /tmp/base && PYTHONPATH=/tmp/site_base:/tmp/site BENCH_GIT_COMMIT=$(cat /tmp/src/.gpu_meshes/base_commit) timeout $(cap ${ABCAP:-75}) \
      python3 studies/bench_core/bench_core.py --device cuda --scene ${ABSCENES:-intact,fractured} --sizes ${ABSIZES:-5e4,1e6} --repeats 2 --out $R/benchab/base$i) >>$L 2>&1
    timeout $(cap ${ABCAP:-75}) python3 studies/bench_core/bench_core.py --device cuda --scene ${ABSCENES:-intact,fractured} --sizes ${ABSIZES:-5e4,1e6} --repeats 2 --out $R/benchab/head$i >>$L 2>&1
  done; fi
if want labab; then el "== lab ucs at the lab A/B base (.gpu_run/labbase.tar, its commit in labbase_commit): run beside part lab"
  rm -rf /tmp/labbase && mkdir -p /tmp/labbase && tar -xf .gpu_meshes/labbase.tar -C /tmp/labbase
  python3 -m pip install -q --no-index --no-deps --no-build-isolation --target /tmp/site_labbase /tmp/labbase >>$L 2>&1
  (cd /tmp/labbase && PYTHONPATH=/tmp/site_labbase:/tmp/site BENCH_GIT_COMMIT=$(cat /tmp/src/.gpu_meshes/labbase_commit) timeout $(cap 170) \
    python3 studies/lab_ucs/lab_ucs.py --device cuda --mesh /tmp/src/.gpu_meshes/ucs_lab.vtu --loading ${LABLOADING:-constant,two_speed} --out $R/labbase) >>$L 2>&1; fi
if want redetect; then el "== one re-detection after breakage and one row read, in parts: this tree, then the lab A/B base's engine"
  # (stage the base at the tree before the device-side active set: bash studies/gpu_stage_base.sh f9456d9 6981ab3)
  timeout $(cap 60) python3 studies/bench_contact/redetect_breakage.py --device cuda --ks ${REDETKS:-1,8} --out $R/redetect >>$L 2>&1
  if [ -f .gpu_meshes/labbase.tar ]; then
    rm -rf /tmp/labbase && mkdir -p /tmp/labbase && tar -xf .gpu_meshes/labbase.tar -C /tmp/labbase
    python3 -m pip install -q --no-index --no-deps --no-build-isolation --target /tmp/site_labbase /tmp/labbase >>$L 2>&1
    PYTHONPATH=/tmp/site_labbase:/tmp/site timeout $(cap 60) python3 studies/bench_contact/redetect_breakage.py --device cuda \
      --ks ${REDETKS:-1,8} --commit $(cat .gpu_meshes/labbase_commit) --out $R/redetect >>$L 2>&1; fi; fi
if want fused; then el "== the fused split step against the Solver's two-kernel step (bench_core/fused_step.py)"
  timeout $(cap ${FUSEDCAP:-120}) python3 studies/bench_core/fused_step.py --device cuda --sizes ${FUSEDSIZES:-5e4,1e6} \
    ${FUSEDVARIANTS:+--variants $FUSEDVARIANTS} --out $R/fused >>$L 2>&1; fi
if want bench; then el "== bench_core"
  timeout $(cap 150) python3 studies/bench_core/bench_core.py --device cuda --scene intact,fractured --sizes 1e4,1e5,1e6 --repeats 3 --out $R/bench >>$L 2>&1
  timeout $(cap 60) python3 studies/bench_core/bench_core.py --device cuda --scene intact --shape square,disc --precision float64 --sizes 1e6 --repeats 3 --out $R/bench >>$L 2>&1; fi
if want bench6; then el "== bench_core, 1e6 triangles, float32 (the targets' size)"
  timeout $(cap 60) python3 studies/bench_core/bench_core.py --device cuda --scene intact,fractured --sizes 1e6 --repeats 3 --out $R/bench >>$L 2>&1; fi
if want disc6; then el "== bench_core, disc (BD) shape, 1e6 triangles, float32, intact and fractured"
  timeout $(cap 80) python3 studies/bench_core/bench_core.py --device cuda --scene intact,fractured --shape disc --sizes 1e6 --repeats 3 --out $R/bench >>$L 2>&1; fi
if want frac6; then el "== bench_core, fractured, 1e6 triangles, float32"
  timeout $(cap 60) python3 studies/bench_core/bench_core.py --device cuda --scene fractured --sizes 1e6 --repeats 3 --out $R/bench >>$L 2>&1; fi
if want split; then el "== fused vs split couple pass (bench_core/split_vs_fused.py)"
  mkdir -p $R/bench; timeout $(cap 60) python3 studies/bench_core/split_vs_fused.py 1e4,3e4,1e5 $R/bench/split.json >>$L 2>&1; fi
if want splitin; then el "== split_step alone with its uniform inputs varied (bench_core/split_step_inputs.py)"
  mkdir -p $R/bench; timeout $(cap 90) python3 studies/bench_core/split_step_inputs.py 1e6 $R/bench/split_step_inputs.json >>$L 2>&1; fi
if want variants; then el "== compile options of the contact kernels (bench_core/contact_variants.py)"
  mkdir -p $R/bench; timeout $(cap 100) python3 studies/bench_core/contact_variants.py 1e6 $R/bench/variants.json >>$L 2>&1; fi
if want notw; then el "== bench_core without work accounting (what track_work costs)"
  timeout $(cap 40) python3 studies/bench_core/bench_core.py --device cuda --scene intact --sizes 1e6 --repeats 2 --no-track-work --out $R/bench_notw >>$L 2>&1; fi
if want lab; then el "== lab ucs"
  timeout $(cap ${LABCAP:-170}) python3 studies/lab_ucs/lab_ucs.py --device cuda --mesh .gpu_meshes/ucs_lab.vtu --loading ${LABLOADING:-constant,two_speed} \
    ${LABDET:+--deterministic} ${LABPROFILE:+--profile} --out $R/lab${LABDET:-}${LABPROFILE:-} >>$L 2>&1; fi
# the CLI and pytest run from a folder without warpfdem/ in it: the source tree's copy lacks
# warpfdem.kernels (installed from kernels/) and would shadow the installed package
T=/tmp/t; rm -rf $T && mkdir -p $T && cp -r tests examples $T/
if want small; then el "== the examples, profiled (host phases of small scenes)"
  mkdir -p $R/small
  for t in ucs:ucs-50x100mm-h2.5mm-seed1 bd:bd-d50mm-h2mm-seed1; do
    (cd $T && timeout $(cap 40) python3 -m warpfdem.cli run examples/${t%%:*}.toml --device cuda --out /tmp/small_${t%%:*} \
      --set solver.profile=true --set output.pictures=false --set "mesh.file=\"/tmp/src/.gpu_meshes/speed_error/${t##*:}.vtu\"") >>$L 2>&1
    cp /tmp/small_${t%%:*}/summary.json $R/small/${t%%:*}-summary.json 2>/dev/null; done; fi
if want tests; then el "== tests on CUDA (block-summed work, determinism, joints; those needing gmsh fail here: no gmsh)"
  (cd $T && WARPFDEM_TEST_DEVICES=cuda:0 timeout $(cap 100) python3 -m pytest -q -rA -p no:cacheprovider \
    tests/test_energy.py tests/test_determinism.py tests/test_joints.py tests/test_graphs.py tests/test_launch.py tests/test_fused_step.py \
    tests/test_broad_phase.py tests/test_lab.py::test_host_mirror_reads_what_each_array_holds tests/test_lab_batch.py::test_batch_matches_single_runs) \
    >>$L 2>&1; echo "pytest rc $?" >>$L; fi
if want calplan; then el "== the lab calibrations' dry runs timed on this GPU (calibrate --dry-run --measure)"
  mkdir -p $R/calplan; for m in mortar granite; do
    (cd $T && timeout $(cap 60) python3 -m warpfdem.cli calibrate /tmp/src/studies/calibration_lab/$m.toml --dry-run --device cuda \
      --measure 500 > $R/calplan/$m.txt) >>$L 2>&1; done; fi
if want batch; then el "== batch"
  timeout $(cap 60) python3 studies/batch_eval/batch_eval.py --device cuda --ks 1,8 >>$L 2>&1; mkdir -p $R/batch; cp studies/batch_eval/results/*nvidia* $R/batch/ 2>/dev/null; fi
if want batch20; then el "== batch, K = 1, 4, 16 UCS at h 1 mm, batches only (issue 20 item 4)"
  timeout $(cap 150) python3 studies/batch_eval/batch_eval.py --device cuda --ks ${BATCHKS:-1,4,16} --element-size 0.001 --no-singles ${BATCHPROFILE:+--profile} ${BATCHBREAK:+--breakage-chunks $BATCHBREAK} --out $R/batch20${BATCHBREAK:-} >>$L 2>&1; fi
if want lprog; then el "== loading programme on the examples (constant vs two_speed)"
  timeout $(cap 60) python3 studies/loading_programme/loading_programme.py --device cuda --mesh-ucs .gpu_meshes/speed_error/ucs-50x100mm-h2.5mm-seed1.vtu \
    --mesh-bd .gpu_meshes/speed_error/bd-d50mm-h2mm-seed1.vtu --out $R/lprog >>$L 2>&1; fi
if want det; then el "== determinism"
  timeout $(cap 45) python3 studies/determinism/determinism.py --device cuda --ucs-h 0.001 --out $R/det >>$L 2>&1; fi
if want stab; then el "== stability"
  timeout $(cap 90) python3 studies/stability/stability.py --device cuda --cases big,shatter,platen10,spin,sliver50 --work /tmp/stabwork --out $R/stab >>$L 2>&1; fi
if want stab2; then el "== stability, two cases (energy balance of the block-summed work on CUDA)"
  timeout $(cap 40) python3 studies/stability/stability.py --device cuda --cases big,platen10 --work /tmp/stabwork --out $R/stab >>$L 2>&1; fi
if want contact; then el "== bench_contact"
  timeout $(cap 40) python3 studies/bench_contact/bench_contact.py --device cuda --precision float32 --out $R/contact >>$L 2>&1; fi
if want seeds; then el "== seed scatter: warpfdem sweep on Dask (one worker per GPU, batched), UCS and BD examples"
  (cd $T && timeout $(cap 420) python3 /tmp/src/studies/seed_scatter/run.py --seeds ${SEEDS:-8} --out /tmp/seeds --results $R/seeds) >>$L 2>&1
  mkdir -p $R/seeds; for t in ucs bd; do cp /tmp/seeds/$t/results.csv $R/seeds/sweep-$t.csv 2>/dev/null; done; fi
if want bdload; then el "== BD loading geometries: crack origin and BTS (flat, jaws, cushion)"
  (cd $T && timeout $(cap 300) python3 /tmp/src/studies/bd_loading/run.py --seeds ${BDSEEDS:-4} --out /tmp/bdl --results $R/bdload) >>$L 2>&1
  mkdir -p $R/bdload; cp /tmp/bdl/results.csv $R/bdload/sweep.csv 2>/dev/null; fi
if want calib; then el "== calibrations at lab resolution (studies/calibration_lab: CALIB = mortar,granite; resumed from .gpu_run/calib/<m>)"
  for m in $(echo ${CALIB:-mortar} | tr , ' '); do
    mkdir -p $R/calib; [ -d .gpu_meshes/calib/$m ] && cp -r .gpu_meshes/calib/$m $R/calib/
    (cd $T && timeout $(cap 540) python3 /tmp/src/studies/calibration_lab/run.py $m --device cuda --out $R/calib/$m) >>$L 2>&1
    # the bulk files of finished runs only: a run cut by the cap keeps run.h5 beside its checkpoint to resume
    echo "calibration $m rc $?" >>$L; for s in $R/calib/$m/sims/*/; do [ -f $s/checkpoint.npz ] || rm -f $s/run.h5 $s/*.xdmf; done; done; fi
if want se; then el "== speed_error"
  l=$(cap 420); [ $l -gt 40 ] && timeout $l python3 studies/speed_error/speed_error.py --device cuda --budget-seconds $(( l - 35 )) --loading --out $R/se >>$L 2>&1; fi
el "== done"
tail -c 7000 $L
