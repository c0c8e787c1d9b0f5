// How the page talks: every sentence is written into the aria-live region (a screen reader
// reads it), spoken with the Web Speech API (for a user without one), and marked by a
// vibration whose pattern says the kind of answer without words.

export const PATTERNS = {
  localized: [200],
  uncertain: [100, 100, 100, 100, 100],
  not_found: [500, 200, 500],
  off_route: [100, 60, 100, 60, 100, 60, 100],
  arrived: [200, 100, 200, 100, 600],
  waiting: [60],
  error: [800],
};

const ALOUD_KEY = 'wayfinder.speakAloud';

let answerBox = null;
let problemBox = null;

// Off for a screen reader's user, who hears the live region already: a preference, kept.
export function speaksAloud() {
  return localStorage.getItem(ALOUD_KEY) !== 'off';
}

export function setSpeaksAloud(on) {
  localStorage.setItem(ALOUD_KEY, on ? 'on' : 'off');
}

export function attach(answer, problem) {
  answerBox = answer;
  problemBox = problem;
}

export function speak(text) {
  if (!speaksAloud() || !window.speechSynthesis || !window.SpeechSynthesisUtterance) return;
  // A new answer replaces what is still being read: the latest is what counts.
  window.speechSynthesis.cancel();
  const utterance = new SpeechSynthesisUtterance(text);
  utterance.lang = document.documentElement.lang || 'en';
  window.speechSynthesis.speak(utterance);
}

export function vibrate(kind) {
  if (navigator.vibrate && PATTERNS[kind]) navigator.vibrate(PATTERNS[kind]);
}

// An answer (or progress): shown in the live region, spoken, and felt.
export function say(text, kind) {
  if (problemBox) problemBox.textContent = '';
  if (answerBox) answerBox.textContent = text;
  speak(text);
  if (kind) vibrate(kind);
}

// A failure, in the service's own words: the alert region, spoken, and the error pattern.
export function complain(text) {
  if (answerBox) answerBox.textContent = '';
  if (problemBox) problemBox.textContent = text;
  speak(text);
  vibrate('error');
}
