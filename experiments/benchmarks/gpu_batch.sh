#!/usr/bin/env bash
# The pending GPU measurements in one bounded batch (run from the repo root on a GPU machine):
#   WHAT="mjx first compile eval" BUDGET=560 bash experiments/benchmarks/gpu_batch.sh
# WHAT picks the steps (issue 17: mjx first compile eval launch (LLIM); issue 22: pcomp kern tput
# roof ptest jtest (the replay contract tests on the Pallas / jax path; PFILES, PK, PLIM) roofp
# tputp tcmp told (tcmp with the code in OLD; both at CMP_RUNS runs, CMP_LIM s) tflat roofflat
# (tcmp and roofp with --flat-optimizer) tvar (tcmp's rows with the flags in TARGS, on the
# paths in TVAR_KERNELS) tflag (tcmp's rows on TVAR_KERNELS with XLA_FLAGS=TFLAGS) ktime
# (kernel_times.py at each of KT_RUNS runs on KT_KERNELS, extra flags KT_ARGS) dense
# (dense_rmsprop.py at DENSE_RUNS runs, extra flags DENSE_ARGS, limit DENSE_LIM s) dtest (the
# fused kernel's tests, compiled) tfused (CartPole at FUSED_RUNS runs for each MODE:TILE of
# FUSED_SET, --fused-rmsprop MODE --fused-tile TILE, on TVAR_KERNELS) hfused (each HFUSED_SET
# MODE:TILE's HLO at 1,024 runs and its kernels of >= 100 MB, copies included) tupd (CartPole
# at UPD_RUNS runs with each --fused-update of UPD_SET) ufused (fused_update.py at UF_RUNS runs,
# extra flags UF_ARGS, limit UF_LIM s) utest (the fused update's tests, compiled; UK: their
# -k) pcli (the CLI on both replay paths, and the write of 1,000 entries on the Pallas path) rahead
# (the update with the next add and sample as one kernel: the profile's replay rows, the step at
# CMP_RUNS runs with --replay-ahead off and on, its kernel trace, its compiled tests) rstep (one
# run's replay step with the tree's branching, Triton's warps and the scan's unroll varied; the
# train step with the scan unrolled 4 times, or not) next (the defaults against 8 replay warps,
# the update carried ahead and the scan unrolled 4 times: the profile at 1 run, the step at 1, 64
# and 1,024; then the compiled tests at 8 warps)
# cmdbuf;
# issue 18: diag, ll = the LunarLander ablation cells: LL_SEEDS="0 5 10 15" seed groups, each
# group's two sweeps (main, mu) as parallel jobs of LL_WORKERS=2 host workers). A step that would
# end past BUDGET seconds is skipped. Output: $OUT/bench.log (OUT defaults to ./gpu_out), the
# roofline JSON and HLO, ll_<seed>_<sweep>.log and ll.tgz.
set -u
export PYTHONUNBUFFERED=1
OUT=${OUT:-gpu_out}; mkdir -p "$OUT"
log=$OUT/bench.log
deadline=$(( $(date +%s) + ${BUDGET:-560} ))
step() { local lim=$1; shift
  if (( $(date +%s) + lim > deadline )); then echo "### skipped (time): $*" | tee -a "$log"; return; fi
  echo "### $(date +%T) [$lim s] $*" | tee -a "$log";
  local t=$(date +%s); timeout "$lim" "$@" 2>&1 | grep -v '^ *[0-9,]*/[0-9,… ]' | tee -a "$log";
  echo "### rc=${PIPESTATUS[0]} after $(( $(date +%s) - t )) s" | tee -a "$log"; }
nvidia-smi --query-gpu=name --format=csv,noheader | tee -a "$log"
B=experiments/benchmarks
for what in ${WHAT:-mjx first compile eval kern}; do case $what in
  mjx) step 120 python $B/mjx_solver.py --time --envs-names halfcheetah,ant --settings env,ls8,ls4 --runs 40 ;;
  first) step 120 python $B/first_step.py --launches 2 -- env=halfcheetah total_steps=2000 seeds=1 eval_every=1000 variant=fper
         step 90 python $B/first_step.py --launches 2 -- env=ant total_steps=2000 seeds=1 eval_every=1000 variant=fper ;;
  compile) step 150 python $B/compile_time.py --no-cache env=halfcheetah total_steps=2000 seeds=1 eval_every=1000 variant=fper ;;
  eval) step 150 python $B/eval_share.py --envs halfcheetah --runs 40 --repeats 1 --eval-every 1000 ;;
  tput) step 150 python $B/train_throughput.py --only cartpole --cartpole-runs 1,64,1024 --profile --no-env-only
        step 100 python $B/train_throughput.py --only cartpole --cartpole-runs 1,64 --no-env-only --replay-kernels pallas ;;
  roof) step 150 python $B/roofline.py --widths 1,64,1024 --json "$OUT/roofline.json" --hlo-dir "$OUT/hlo" ;;
  launch) A="env=halfcheetah total_steps=2000 seeds=1 eval_every=1000 variant=fper"
          step 90 python $B/first_step.py --launches 1 -- $A
          step ${LLIM:-90} python $B/first_step.py --launches 1 --compile-threads 1 -- $A ;;
  ptest|jtest) K=pallas; [ $what = jtest ] && K=jax  # the contract tests on either tree path
         for f in ${PFILES:-tests/replay/test_sum_tree.py tests/replay/test_buffer.py \
                  tests/replay_kernels tests/replay/test_hardening.py tests/replay/test_freshness.py}; do
           FPER_TEST_KERNELS=$K step ${PLIM:-120} python -m pytest -p no:cacheprovider -q -rf \
             --tb=short "$f" -k "${PK:-not 1000-8}"
         done ;;
  roofp) step 120 python $B/roofline.py --widths 1 --replay-kernels pallas --hlo-dir "$OUT/hlo_pallas"
         step 30 python $B/roofline.py --attribute-hlo "$OUT/hlo_pallas/sweep_R1.hlo.txt" ;;
  tcmp) for K in jax pallas; do  # CartPole at CMP_RUNS (1,64) runs on either replay path
          step ${CMP_LIM:-100} python $B/train_throughput.py --only cartpole \
            --cartpole-runs ${CMP_RUNS:-1,64} --no-env-only --replay-kernels $K
        done ;;
  told) PYTHONPATH="${OLD:-.cmp_old}:${PYTHONPATH:-}" step 20 python -P -c \
          "import fper_jax; print('old tree:', fper_jax.__file__)"
        for K in jax pallas; do  # CartPole at 1 and 64 runs with an earlier tree (OLD: a folder
          # holding an earlier commit's fper_jax/ and experiments/benchmarks/, e.g. git archive)
          PYTHONPATH="${OLD:-.cmp_old}:${PYTHONPATH:-}" step ${CMP_LIM:-100} python \
            "${OLD:-.cmp_old}/$B/train_throughput.py" --only cartpole \
            --cartpole-runs ${CMP_RUNS:-1,64} --no-env-only --replay-kernels $K
        done ;;
  tflat) for K in jax pallas; do  # tcmp's rows with the DQN optimizer on one flat vector
          step ${CMP_LIM:-100} python $B/train_throughput.py --only cartpole \
            --cartpole-runs ${CMP_RUNS:-1,64} --no-env-only --replay-kernels $K --flat-optimizer
        done ;;
  tvar) for K in ${TVAR_KERNELS:-pallas}; do  # tcmp's rows with the extra flags in TARGS
          step ${CMP_LIM:-100} python $B/train_throughput.py --only cartpole \
            --cartpole-runs ${CMP_RUNS:-1,64} --no-env-only --replay-kernels $K ${TARGS:-}
        done ;;
  roofflat) step 120 python $B/roofline.py --widths 1 --replay-kernels pallas --flat-optimizer \
              --hlo-dir "$OUT/hlo_flat" ;;
  pcli) for K in jax pallas; do  # the CLI on either replay path: CartPole as README, halfcheetah
          step 150 python -m fper_jax.train env=cartpole replay_kernels=$K out="$OUT/cli_cp_$K" \
            compile_cache=none
          step 200 python -m fper_jax.train env=halfcheetah total_steps=4000 seeds=2 \
            eval_every=2000 variant=[fper,fper_lp] replay_kernels=$K out="$OUT/cli_hc_$K" \
            compile_cache=none
        done
        FPER_TEST_KERNELS=pallas step ${PLIM:-300} python -m pytest -p no:cacheprovider -q -rf \
          --tb=short tests/replay/test_sum_tree.py -k "1000-8" ;;
  ktime) for R in ${KT_RUNS:-1 1024}; do  # each kernel's device time (a profiler trace)
           step 120 python $B/kernel_times.py --runs $R --replay-kernels ${KT_KERNELS:-pallas} \
             --top 60 --json "$OUT/kt_R$R.json" --hlo-dir "$OUT/hlo_kt" ${KT_ARGS:-}
         done ;;
  tflag) XLA_FLAGS="${TFLAGS:---xla_gpu_enable_triton_gemm=false}" step ${CMP_LIM:-100} \
           python $B/train_throughput.py --only cartpole --cartpole-runs ${CMP_RUNS:-1,64} \
           --no-env-only --replay-kernels ${TVAR_KERNELS:-pallas} ;;
  dense) step ${DENSE_LIM:-120} python $B/dense_rmsprop.py --runs ${DENSE_RUNS:-1,64,1024} ${DENSE_ARGS:-} ;;
  dtest) step 240 python -m pytest -p no:cacheprovider -q -rf --tb=short \
           tests/agents/test_dense_rmsprop.py tests/agents/test_fused_rmsprop.py ;;
  tfused) for F in ${FUSED_SET:-off:64x64/w4 on:64x64/w4 on:64x64/w4/unordered on-dx:32x128/w4 \
                    on-dx:32x128/w4/outer on:64x64/w4/outer on:64x64/w4/xla}; do  # optax, fused
            step ${CMP_LIM:-100} python $B/train_throughput.py --only cartpole \
              --cartpole-runs ${FUSED_RUNS:-1,64,1024} --no-env-only \
              --replay-kernels ${TVAR_KERNELS:-pallas} --fused-rmsprop ${F%%:*} --fused-tile ${F#*:}
          done ;;
  tupd) for U in ${UPD_SET:-off auto c32/w4 c64/w4}; do  # the whole update as one kernel
          step ${CMP_LIM:-100} python $B/train_throughput.py --only cartpole \
            --cartpole-runs ${UPD_RUNS:-1,64,1024} --no-env-only \
            --replay-kernels ${TVAR_KERNELS:-pallas} --fused-update $U
        done ;;
  rahead) step 100 python $B/train_throughput.py --only cartpole --cartpole-runs 1 --profile \
           --no-env-only --replay-kernels pallas  # both replay rows of the profile
          for A in off on; do  # each step's update in the next step's replay kernel, or not
            step ${CMP_LIM:-100} python $B/train_throughput.py --only cartpole \
              --cartpole-runs ${CMP_RUNS:-1,64} --no-env-only --replay-kernels pallas --replay-ahead $A
          done
          step 120 python $B/kernel_times.py --runs 1 --replay-kernels pallas --replay-ahead on \
            --top 40 --json "$OUT/kt_ahead_R1.json"
          FPER_TEST_KERNELS=pallas step ${PLIM:-200} python -m pytest -p no:cacheprovider -q -rf \
            --tb=short tests/replay_kernels/test_buffer_kernels.py tests/test_loop.py \
            -k "update_add_and_sample or replay_kernel" ;;
  rstep) step 150 python $B/replay_step.py --branching 16,32,64,128 --trace  # the replay step's
          step 100 python $B/replay_step.py --warps 1,2,8 --trace          # kernel settings
          step 100 python $B/replay_step.py --unroll 2,4,8 --trace
          for U in 1 4; do  # the train step's scan unrolled, or not
            step 100 python $B/train_throughput.py --only cartpole --cartpole-runs 1,64 \
              --no-env-only --replay-kernels pallas --scan-unroll $U
          done ;;
  next) C="--replay-warps 8 --replay-ahead on --scan-unroll 4"  # the candidate GPU defaults
        for V in "" "$C"; do
          step 100 python $B/train_throughput.py --only cartpole --cartpole-runs 1 --profile \
            --no-env-only --replay-kernels pallas $V
          step 120 python $B/train_throughput.py --only cartpole --cartpole-runs 64,1024 \
            --no-env-only --replay-kernels pallas $V
        done
        FPER_TEST_KERNELS=pallas FPER_TEST_REPLAY_WARPS=8 step ${PLIM:-200} python -m pytest \
          -p no:cacheprovider -q -rf --tb=short tests/replay_kernels/test_buffer_kernels.py \
          tests/test_loop.py -k "update_add_and_sample or replay_kernel"
        FPER_TEST_KERNELS=pallas FPER_TEST_REPLAY_WARPS=8 step ${PLIM:-200} python -m pytest \
          -p no:cacheprovider -q -rf --tb=short tests/replay ;;
  ufused) step ${UF_LIM:-150} python $B/fused_update.py --runs ${UF_RUNS:-1,64,1024} ${UF_ARGS:-} ;;
  utest) step ${PLIM:-300} python -m pytest -p no:cacheprovider -q -rf --tb=short \
           tests/agents/test_fused_dqn.py ${UK:+-k "$UK"} ;;
  hfused) for F in ${HFUSED_SET:-on:64x64/w4 on:64x64/w4/unordered}; do  # the step's big kernels
            d="$OUT/hlo_fused_${F//[:\/]/_}"
            step 150 python $B/roofline.py --widths 1024 --replay-kernels pallas \
              --fused-rmsprop ${F%%:*} --fused-tile ${F#*:} --hlo-dir "$d"
            step 30 python $B/roofline.py --attribute-hlo "$d/sweep_R1024.hlo.txt" --large-mb 100
          done ;;
  tputp) step 100 python $B/train_throughput.py --only cartpole --cartpole-runs 1 --profile \
           --no-env-only --replay-kernels pallas ;;
  cmdbuf) CB="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"
          step 100 python $B/train_throughput.py --only cartpole --cartpole-runs 1,64 --no-env-only
          XLA_FLAGS="$CB" step 100 python $B/train_throughput.py --only cartpole --cartpole-runs 1,64 --no-env-only
          XLA_FLAGS="$CB" step 100 python $B/train_throughput.py --only cartpole --cartpole-runs 1,64 \
            --no-env-only --replay-kernels pallas ;;
  diag) step 90 python $B/diagnostics_cost.py --runs 1,1024 --repeats 5 ;;
  pcomp) step 220 python $B/pallas_compile.py --timeout 30 ;;
  kern) step 90 python $B/replay_kernels.py --sizes 1e4,1e6 --batches 32 --levels match,barrier
        step 80 python $B/replay.py --sizes 1e4,1e6 --batches 32 --peers flashbax,cpprb --runs 1024 --kernels jax
        step 60 python $B/replay.py --sizes 1e4,1e6 --batches 32 --peers '' --runs 1024 --kernels pallas ;;
  ll) export XLA_PYTHON_CLIENT_PREALLOCATE=false
      lim=$(( deadline - $(date +%s) - 30 ))
      for s in ${LL_SEEDS:-0 5 10 15}; do for sw in main mu; do
        (cd experiments && timeout "$lim" python ablation_freshness.py --only lunarlander \
          --sweep $sw --seed "$s" --seeds 5 --set host_workers=${LL_WORKERS:-2} --resamples 200 \
          > "$OUT/ll_${s}_$sw.log" 2>&1) &
      done; done
      wait
      tar czf "$OUT/ll.tgz" --exclude=checkpoints experiments/results/ablation_freshness/lunarlander ;;
esac; done
