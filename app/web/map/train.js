// Training: POST /v1/buildings/{id}/train, then the job's progress from GET /v1/jobs/{id}, and
// the index's state and version once it is done.

import { describeError } from '../web/common/api.js';
import { $, say, setProgress } from './dom.js';

export function setupTrain(ctx) {
  const button = $('train');
  const bar = $('train-progress');
  const message = $('train-message');
  const error = $('train-error');
  // While a training runs the button stays focusable (aria-disabled), so the keyboard keeps its place.
  let busy = false;

  async function train() {
    say(error, '');
    const body = {};
    const vocabulary = $('vocabulary').value.trim();
    if (vocabulary) body.vocabulary_size = Number(vocabulary);
    if (busy) return;
    busy = true;
    button.setAttribute('aria-disabled', 'true');
    setProgress(bar, 0);
    say(message, 'Asking the server to train…');
    try {
      const { job_id: jobId } = await ctx.call(ctx.buildingPath('/train'), {
        json: body,
        onWait: (s) => say(message, `The server is busy; asking again in ${s} s.`),
      });
      const job = await ctx.waitForJob(jobId, bar, message);
      if (!job) return;
      if (job.state === 'failed') {
        say(message, '');
        say(error, `Training failed: ${job.error || job.message}`);
        return;
      }
      await ctx.refreshBuilding();
      const index = ctx.building.index;
      const notes = job.result && job.result.notes && job.result.notes.length ? ` ${job.result.notes.join(' ')}` : '';
      say(
        message,
        `Training done: the index is ${index.state}, version ${index.version}, with ${index.n_images} photos.${notes}`,
      );
    } catch (e) {
      say(message, '');
      say(error, describeError(e));
    } finally {
      busy = false;
      button.removeAttribute('aria-disabled');
    }
  }

  button.addEventListener('click', train);
  return {
    reset() {
      setProgress(bar, 0);
      say(message, '');
      say(error, '');
      busy = false;
      button.removeAttribute('aria-disabled');
    },
  };
}
