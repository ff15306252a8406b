// Shared by the labelling page and the dashboard: API calls over the session cookie, login.

export class ApiError extends Error {
  constructor(status, detail) {
    super(typeof detail === "string" ? detail : JSON.stringify(detail));
    this.status = status;
  }
}

// status 0: the service could not be reached at all
export async function api(method, path, body, { keepalive = false } = {}) {
  let response;
  try {
    response = await fetch(path, {
      method,
      credentials: "same-origin",
      keepalive,
      headers: body === undefined ? {} : { "Content-Type": "application/json" },
      body: body === undefined ? undefined : JSON.stringify(body),
    });
  } catch (error) {
    throw new ApiError(0, "the service cannot be reached");
  }
  if (response.status === 204) return null;
  let data = null;
  try { data = await response.json(); } catch { data = null; }
  if (!response.ok) throw new ApiError(response.status, data?.detail ?? response.statusText);
  return data;
}

export const $ = (id) => document.getElementById(id);

export function show(element, visible) { element.hidden = !visible; }

const NOTICE_KEY = "rlhf.logout-notice";
// Tabs of one browser share the session cookie: when one logs in as someone else or logs out,
// the others start again (else they would go on showing one person and answer as another).
const sessionChannel = "BroadcastChannel" in window ? new BroadcastChannel("rlhf.session") : null;

// Resolves with the caller (`/api/v1/me`) once logged in; shows the login form until then.
// `beforeLogout` runs (awaited) before the session is ended.
export async function session({ roles, onLogout, beforeLogout }) {
  const loginSection = $("login");
  const error = $("login-error");
  const logout = $("logout");
  logout.onclick = async () => {
    logout.disabled = true;
    try { await beforeLogout?.(); } catch { /* logging out goes on */ }
    try {
      await api("DELETE", "/api/v1/session");
    } catch (e) {  // the service deletes the cookie even when it cannot end the session's copies (503)
      sessionStorage.setItem(NOTICE_KEY, e.status === 0 ?
        "The service could not be reached, so you are still logged in: log out again when it is back." : e.message);
    }
    onLogout?.();
    sessionChannel?.postMessage({ id: null });
    location.reload();
  };
  // at the login form: a log-in in another tab logs this one in too
  if (sessionChannel) sessionChannel.onmessage = (event) => { if (event.data?.id) location.reload(); };
  const notice = sessionStorage.getItem(NOTICE_KEY);
  if (notice) { sessionStorage.removeItem(NOTICE_KEY); error.textContent = notice; }
  const accept = (me) => {
    if (!roles.includes(me.role)) {
      const article = (word) => (/^[aeiou]/i.test(word) ? "an" : "a");
      error.textContent = `This token is ${article(me.role)} ${me.role} token; this page needs ` +
        `${article(roles[0])} ${roles.join(" or ")} token.`;
      return false;
    }
    $("who").textContent = `${me.name} (${me.role})`;
    show(logout, true);
    show(loginSection, false);
    if (sessionChannel) sessionChannel.onmessage = (event) => { if (event.data?.id !== me.id) location.reload(); };
    return true;
  };
  let unreachable = false;  // the service is down or its database is: the cookie may well be good
  try {
    const me = await api("GET", "/api/v1/me");
    if (accept(me)) return me;
  } catch (e) {
    unreachable = e.status === 0 || e.status >= 500;
    if (e.status !== 401) error.textContent = `The service answered: ${e.message}` + (unreachable ? "; retrying." : "");
  }
  show(loginSection, true);
  $("token").focus();
  return new Promise((resolve) => {
    if (unreachable) {  // ask again until it answers: a valid session then goes on without a token
      const retry = setInterval(async () => {
        try {
          const me = await api("GET", "/api/v1/me");
          clearInterval(retry);
          error.textContent = "";
          if (accept(me)) resolve(me);
        } catch (e) {
          if (e.status === 401) { clearInterval(retry); error.textContent = ""; }  // no session: log in
        }
      }, 3000);
    }
    $("login-form").onsubmit = async (event) => {
      event.preventDefault();
      error.textContent = "";
      try {
        const me = await api("POST", "/api/v1/session", { token: $("token").value.trim() });
        sessionChannel?.postMessage({ id: me.id });  // the cookie changed for every tab
        if (accept(me)) resolve(me);
      } catch (e) {
        error.textContent = e.status === 401 ? "That token is not valid, or it was revoked." :
          e.status === 0 ? "The service cannot be reached. Try again in a moment." : `Login failed: ${e.message}`;
      }
    };
  });
}

export function fmt(value, digits = 2) {
  if (value === null || value === undefined || Number.isNaN(value)) return "–";
  return typeof value === "number" ? (Number.isInteger(value) ? String(value) : value.toFixed(digits)) : String(value);
}
