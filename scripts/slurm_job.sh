#!/bin/bash
# A long hmpnm run as a chain of SLURM jobs: each part runs until shortly before its time limit,
# checkpoints, and submits the next part, which continues from the checkpoint bit for bit.
#
#   sbatch scripts/slurm_job.sh runs/reference.toml out/big --set lattice.n=2048 --set run.step_rule=batched
#
# Arguments: CONFIG OUTPUT_DIR [more hmpnm run arguments, e.g. --set ... or PETSc options].
# The first part starts the run; later parts (and a resubmission after a node failure) restart it
# from the newest valid checkpoint in OUTPUT_DIR.  Adapt the #SBATCH lines and the environment
# set-up to the site (module load petsc ..., or the Makefile's .venv on a Debian machine).
#SBATCH --job-name=hmpnm
#SBATCH --ntasks=64
#SBATCH --time=12:00:00
#SBATCH --signal=B:USR1@300          # USR1 to this batch shell 5 minutes before the limit
#SBATCH --output=hmpnm-%j.log

set -u
CONFIG=$1; OUT=$2; shift 2
[ -f .venv/bin/activate ] && source .venv/bin/activate

# A part that ends by itself stops 10 minutes before the limit (--walltime); USR1 is the backstop.
LIMIT=$(squeue -h -j "$SLURM_JOB_ID" -o %l 2>/dev/null || echo "")
WALL=()
if [[ $LIMIT =~ ^([0-9]+-)?([0-9]+):([0-9]+):([0-9]+)$ ]]; then
    days=${BASH_REMATCH[1]%-}; secs=$(( (${days:-0} * 24 + 10#${BASH_REMATCH[2]}) * 3600 + 10#${BASH_REMATCH[3]} * 60 + 10#${BASH_REMATCH[4]} - 600 ))
    (( secs > 60 )) && WALL=(--walltime "$(( secs / 3600 )):$(( secs / 60 % 60 )):$(( secs % 60 ))")
fi

if ls "$OUT"/checkpoints/ckpt_*.h5 >/dev/null 2>&1; then
    ARGS=(--restart "$OUT")
else
    ARGS=("$CONFIG" --output "$OUT")
fi

# srun passes USR1 on to every rank; each finishes its step, all checkpoint together, exit code 4.
trap 'kill -USR1 $PID 2>/dev/null' USR1
srun hmpnm run "${ARGS[@]}" "${WALL[@]}" "$@" &
PID=$!
wait $PID; rc=$?
[ $rc -gt 128 ] && { wait $PID; rc=$?; }      # the trap interrupted the first wait: wait again

case $rc in
    0) echo "hmpnm: run in $OUT finished" ;;
    4) echo "hmpnm: checkpointed before the time limit; submitting the next part"
       sbatch "$0" "$CONFIG" "$OUT" "$@" ;;
    *) echo "hmpnm: exit code $rc (2: bad input, 3: a solver failed; see the log). Not resubmitted." ;;
esac
exit $rc
