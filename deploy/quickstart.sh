#!/usr/bin/env bash
# Set up, then run the main job on its embedded default: the smoke preset end to end (router,
# buffer, both learners, actors) for a few minutes, then evaluate what it trained next to the
# committed models.
set -euo pipefail
cd "$(dirname "$0")/.."
bash deploy/setup.sh
. .venv/bin/activate
RUN=${RUN:-quickstart}
LOGDIR=runs/$RUN
tandem train --preset smoke --run "$RUN" --logdir "$LOGDIR" --duration "${DURATION:-240}"
tandem eval --explorer ppo --explorer-checkpoint "$LOGDIR/checkpoints/explorer.pt" \
  --discriminator cnn --discriminator-checkpoint "$LOGDIR/checkpoints/discriminator.pt" \
  --max-actions 300 --trials 50 --json "$LOGDIR/eval-smoke.json"
# The headline committed model (the first of these that is present).
for MODEL in posemix-shifts-dense posemix-shifts transfer kickstart-turns kickstart quality; do
  if [ -f "models/$MODEL/explorer.pt" ]; then
    tandem eval --explorer ppo --explorer-checkpoint "models/$MODEL/explorer.pt" \
      --discriminator cnn --discriminator-checkpoint "models/$MODEL/discriminator.pt" \
      --noise 0.005 --trials 200 --json "$LOGDIR/eval-$MODEL-model.json"
    break
  fi
done
