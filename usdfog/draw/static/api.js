// The draw server's JSON API (README, "Drawing patterns"). The page is let in by its cookie
// (HttpOnly, SameSite=Strict), which the server set when the page was opened with the printed URL's
// token or the browser's one-time code; neither stays in the address bar or the history.

if (location.search) history.replaceState(null, "", location.pathname);

export class ApiError extends Error {}

export async function api(method, path, body) {
  const options = { method, headers: {}, credentials: "same-origin" };
  if (body !== undefined) {
    options.headers["Content-Type"] = "application/json";
    options.body = JSON.stringify(body);
  }
  const response = await fetch(path, options);
  const data = await response.json().catch(() => ({}));
  if (!response.ok) throw new ApiError(data.error || `${method} ${path}: HTTP ${response.status}`);
  return data;
}

export function imageUrl(name, version, quality) {
  const q = new URLSearchParams({ v: String(version ?? 0) });
  if (quality) q.set("quality", quality);
  return `/api/images/${name}.png?${q}`;
}

export function loadImage(url) {
  return new Promise((resolve, reject) => {
    const img = new Image();
    img.onload = () => resolve(img);
    img.onerror = () => reject(new ApiError(`cannot load ${url.split("?")[0]}`));
    img.src = url;
  });
}

export function events(handlers) {
  const source = new EventSource("/api/events");
  for (const [name, fn] of Object.entries(handlers)) {
    source.addEventListener(name, (e) => fn(JSON.parse(e.data)));
  }
  return source;
}
