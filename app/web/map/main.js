// The mapper's page: sign in with the admin token, pick or create a building, then its graph,
// photos, walks and training (one module each). The token lives in sessionStorage only: never in
// a URL, never in localStorage; signing out forgets it.

import { ApiError, describeError, request } from '../web/common/api.js';
import { $, el, say, sleep, setProgress } from './dom.js';
import { setupGraph } from './graph.js';
import { setupPhotos } from './photos.js';
import { setupTrain } from './train.js';
import { setupWalks } from './walks.js';
import { drawQr } from './qr.js';

const TOKEN_KEY = 'wayfinder-admin-token';
const JOB_POLL_MS = 400;

function storedToken() {
  try {
    return sessionStorage.getItem(TOKEN_KEY);
  } catch (e) {
    return null;
  }
}

const ctx = {
  token: storedToken(),
  building: null, // GET /v1/buildings/{id}
  graph: null, // GET /v1/buildings/{id}/graph
  sections: [],

  // A REST call with the admin token; a 401 (the token changed on the server) signs out.
  async call(path, options = {}) {
    try {
      return await request(path, { ...options, token: ctx.token });
    } catch (error) {
      if (error instanceof ApiError && error.status === 401) signOut(describeError(error));
      throw error;
    }
  },

  buildingPath(suffix = '') {
    return `../v1/buildings/${ctx.building.id}${suffix}`;
  },

  // Poll GET /v1/jobs/{id} until it succeeds or fails, moving `bar`; returns the job, or null
  // when the mapper has left the building meanwhile (the job goes on on the server).
  async waitForJob(jobId, bar, message) {
    const buildingId = ctx.building.id;
    for (;;) {
      if (!ctx.building || ctx.building.id !== buildingId) return null;
      const job = await ctx.call(`../v1/jobs/${jobId}`, { onWait: (s) => say(message, `The server is busy; asking again in ${s} s.`) });
      setProgress(bar, job.state === 'succeeded' ? 1 : job.progress);
      if (job.state === 'succeeded' || job.state === 'failed') return job;
      say(message, job.message ? `${job.state}: ${job.message}` : job.state);
      await sleep(JOB_POLL_MS);
    }
  },

  // The graph changed (saved, loaded or confirmed from a walk): every section redraws.
  graphChanged(graph) {
    ctx.graph = graph;
    for (const section of ctx.sections) if (section.graphChanged) section.graphChanged(graph);
  },

  async refreshBuilding() {
    ctx.building = await ctx.call(ctx.buildingPath());
    showFacts(ctx.building);
    for (const section of ctx.sections) if (section.buildingChanged) section.buildingChanged(ctx.building);
  },
};

function indexWords(index) {
  if (!index || index.state === 'none') return 'not trained yet';
  if (index.state === 'unavailable') return `unavailable: ${index.reason || 'the stored index could not be loaded'}`;
  const parts = [`ready, version ${index.version}`];
  if (index.n_images !== null && index.n_images !== undefined) parts.push(`${index.n_images} photos`);
  if (index.vocabulary_size) parts.push(`${index.vocabulary_size} words`);
  if (index.trained_at) parts.push(`trained ${new Date(index.trained_at).toLocaleString()}`);
  return parts.join(', ');
}

function showFacts(building) {
  $('building-title').textContent = building.name;
  const facts = [
    ['Places', String(building.node_count)],
    ['Photos', String(building.image_count)],
    ['Index', indexWords(building.index)],
  ];
  if (building.index && building.index.state === 'ready' && building.index.reason) facts.push(['Note', building.index.reason]);
  if (building.index && building.index.advice) facts.push(['Advice', building.index.advice]);
  $('building-facts').replaceChildren(...facts.flatMap(([term, value]) => [el('dt', {}, term), el('dd', {}, value)]));
  const link = new URL(`../app/?building=${building.id}`, window.location.href).href;
  $('phone-link').href = link;
  $('phone-link').textContent = link;
  drawQr($('qr'), link);
}

function show(view) {
  $('sign-in').hidden = view !== 'sign-in';
  $('buildings').hidden = view !== 'buildings';
  $('building').hidden = view !== 'building';
  $('sign-out').hidden = view === 'sign-in';
}

function signOut(message = '') {
  try {
    sessionStorage.removeItem(TOKEN_KEY);
  } catch (e) {
    /* storage refused: nothing was kept */
  }
  ctx.token = null;
  ctx.building = null;
  ctx.graph = null;
  for (const section of ctx.sections) if (section.reset) section.reset();
  $('token').value = '';
  history.replaceState(null, '', window.location.pathname);
  show('sign-in');
  say($('sign-in-error'), message);
  $('token').focus();
}

function buildingSummary(building) {
  return `${building.node_count} places, ${building.image_count} photos, index ${indexWords(building.index)}`;
}

async function listBuildings() {
  const body = await ctx.call('../v1/buildings');
  const items = body.buildings.map((building) =>
    el(
      'li',
      {},
      el('button', { type: 'button', onclick: () => openBuilding(building.id), 'aria-describedby': `summary-${building.id}` }, `Open ${building.name}`),
      el('span', { id: `summary-${building.id}`, class: 'hint' }, buildingSummary(building)),
    ),
  );
  $('building-list').replaceChildren(...items);
  say($('buildings-message'), items.length ? '' : 'No building yet: create the first one below.');
  return body.buildings;
}

async function showBuildings(focus = true) {
  ctx.building = null;
  history.replaceState(null, '', window.location.pathname);
  show('buildings');
  await listBuildings();
  if (focus) $('buildings-title').focus();
}

async function openBuilding(id, focus = true) {
  say($('buildings-message'), 'Opening…');
  try {
    ctx.building = await ctx.call(`../v1/buildings/${id}`);
    ctx.graph = await ctx.call(ctx.buildingPath('/graph'));
  } catch (error) {
    say($('buildings-message'), describeError(error));
    return;
  }
  say($('buildings-message'), '');
  history.replaceState(null, '', `#building=${id}`);
  for (const section of ctx.sections) if (section.reset) section.reset();
  showFacts(ctx.building);
  show('building');
  ctx.graphChanged(ctx.graph);
  for (const section of ctx.sections) if (section.opened) section.opened(ctx.building);
  if (focus) $('building-title').focus();
}

async function signIn(event) {
  event.preventDefault();
  const token = $('token').value.trim();
  say($('sign-in-error'), '');
  if (!token) {
    say($('sign-in-error'), 'Type the admin token first.');
    $('token').focus();
    return;
  }
  try {
    // Any admin route checks the token; the building list is the one the next view needs.
    await request('../v1/buildings', { token });
  } catch (error) {
    say($('sign-in-error'), describeError(error));
    $('token').select();
    return;
  }
  ctx.token = token;
  try {
    sessionStorage.setItem(TOKEN_KEY, token);
  } catch (e) {
    /* storage refused: the token lasts as long as this page */
  }
  $('token').value = '';
  try {
    await showBuildings();
  } catch (error) {
    say($('buildings-message'), describeError(error));
  }
}

async function createBuilding(event) {
  event.preventDefault();
  const name = $('new-name').value;
  say($('create-error'), '');
  let building;
  try {
    building = await ctx.call('../v1/buildings', { json: { name } });
  } catch (error) {
    say($('create-error'), describeError(error));
    $('new-name').focus();
    return;
  }
  $('new-name').value = '';
  await openBuilding(building.id);
}

async function start() {
  ctx.sections = [setupGraph(ctx), setupPhotos(ctx), setupWalks(ctx), setupTrain(ctx)];
  $('sign-in-form').addEventListener('submit', signIn);
  $('create-form').addEventListener('submit', createBuilding);
  $('sign-out').addEventListener('click', () => signOut('Signed out: the token is forgotten.'));
  $('back').addEventListener('click', () => showBuildings().catch((e) => say($('buildings-message'), describeError(e))));
  $('print-link').addEventListener('click', () => window.print());
  if (!ctx.token) {
    show('sign-in');
    return;
  }
  try {
    await listBuildings();
  } catch (error) {
    // A 401 has signed out already; anything else leaves the mapper signed in, told why.
    if (ctx.token) {
      show('buildings');
      say($('buildings-message'), describeError(error));
    }
    return;
  }
  const wanted = /^#building=(\d+)$/.exec(window.location.hash);
  if (wanted) await openBuilding(Number(wanted[1]), false);
  else show('buildings');
}

start().catch((error) => {
  // A bug of this page: say so in words, never with a stack trace.
  const message = describeError(error);
  const target = ctx.token ? $('buildings-message') : $('sign-in-error');
  say(target, message);
});
