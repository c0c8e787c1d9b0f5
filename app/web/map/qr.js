// The phone link as a QR code: not drawn yet, the link is printed large instead.
export function drawQr(container) {
  container.replaceChildren();
}
