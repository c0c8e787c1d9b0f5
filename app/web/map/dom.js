// Small DOM helpers for the mapper's page: elements built in code (never from HTML strings, so a
// place's name is always text), messages, and the numbers read back from inputs.

export const $ = (id) => document.getElementById(id);

// el('button', {type: 'button', class: 'quiet', onclick: fn}, 'Text', childNode)
export function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs)) {
    if (value === null || value === undefined || value === false) continue;
    if (key === 'class') node.className = value;
    else if (key.startsWith('on')) node.addEventListener(key.slice(2), value);
    else if (key === 'value') node.value = value;
    else if (key === 'checked') node.checked = Boolean(value);
    else node.setAttribute(key, value === true ? '' : String(value));
  }
  for (const child of children.flat()) {
    if (child !== null && child !== undefined && child !== false) node.append(child);
  }
  return node;
}

export function svg(tag, attrs = {}, ...children) {
  const node = document.createElementNS('http://www.w3.org/2000/svg', tag);
  for (const [key, value] of Object.entries(attrs)) node.setAttribute(key, String(value));
  for (const child of children) node.append(child);
  return node;
}

// Put `text` in a message element (a role=status or role=alert paragraph); empty clears it.
export function say(node, text) {
  node.textContent = text || '';
}

// An input's number, or null when it is empty (or not a number: the service then names the field).
export function numberOrNull(input) {
  const text = input.value.trim();
  if (text === '') return null;
  const value = Number(text);
  return Number.isFinite(value) ? value : text;
}

export function sleep(ms) {
  return new Promise((resolve) => setTimeout(resolve, ms));
}

export function percent(fraction) {
  return `${Math.round(Math.max(0, Math.min(1, fraction)) * 100)} %`;
}

// A progress bar's value, with its percentage as text for browsers that read only that.
export function setProgress(bar, fraction) {
  const value = Math.max(0, Math.min(1, Number(fraction) || 0));
  bar.value = value;
  bar.setAttribute('aria-valuetext', percent(value));
}

// "1 photo", "4 photos".
export function count(n, word, plural = `${word}s`) {
  return `${n} ${n === 1 ? word : plural}`;
}
