// Shared application state and a tiny event bus. Views subscribe; app.js feeds it from the
// WebSocket and the /status, /alarms and /runs polls.

export const ROLES = ['viewer', 'operator', 'engineer', 'admin'];

export const STATE_NAMES = ['IDLE', 'PRELOAD', 'APPROACH', 'REGULATING', 'RETRACT', 'FAULT', 'ESTOP'];
export const ENGAGED_STATES = new Set(['PRELOAD', 'APPROACH', 'REGULATING']);

export const store = {
  connected: false, // WebSocket open and receiving, and the last HTTP poll succeeded
  wsOpen: false,
  httpOk: false,
  everConnected: false,
  state: 'STARTING',
  reason: '',
  status: null, // last GET /status
  loop: null,
  storage: null, // the recorder's storage block from /status
  setpoint: null,
  run: null, // {run_id, stage, cycle, progress} from the status/samples
  runDetail: null, // GET /runs/{id} of the active run
  runStatus: null, // 'running' | 'held' | ...
  recipeCache: new Map(), // recipe_id -> recipe (with stages)
  unacked: [], // unacknowledged alarms (GET /alarms?state=unacked)
  activeAlarms: [], // alarms currently present (from /status)
  tolerance: 0.5, // force tolerance of the active stage, N
  cellId: '',
  me: null, // GET /auth/me: {username, role, auth, csrf_token, idle_timeout_s, ...}
};

export function hasRole(role) {
  return !!store.me && ROLES.indexOf(store.me.role) >= ROLES.indexOf(role);
}

/** '' when the logged-in user has `role` (or higher), else the reason, as the server says it. */
export function roleGate(role) {
  if (hasRole(role)) return '';
  return `requires role ${role}; you are ${store.me ? store.me.role : 'not logged in'}`;
}

// Which role each control needs (server/auth/deps.py on the matching route).
const ACTION_ROLE = {
  enable: 'operator', retract: 'operator', reset: 'operator', start: 'operator', hold: 'operator',
  resume: 'operator', stop: 'operator', setpoint: 'operator', ack: 'operator',
  'recipe-edit': 'engineer',
};

const listeners = new Map();

export function on(event, fn) {
  if (!listeners.has(event)) listeners.set(event, new Set());
  listeners.get(event).add(fn);
  return () => listeners.get(event)?.delete(fn);
}

export function emit(event, data) {
  for (const fn of listeners.get(event) || []) {
    try { fn(data); } catch (err) { console.error(`listener for ${event}`, err); }
  }
}

/**
 * Why the state forbids a control, or '' when it is allowed. Mirrors the server's 409 rules
 * (control.py, run_control.py) so the button is greyed with the same reason beforehand.
 */
export function gate(action) {
  const s = store.state;
  if (!store.connected) return 'no connection to the cell';
  const needs = ACTION_ROLE[action];
  if (needs && !hasRole(needs)) return roleGate(needs);
  const runActive = !!(store.run && store.run.run_id) || store.runStatus === 'running' || store.runStatus === 'held';
  const runId = store.run?.run_id;
  switch (action) {
    case 'enable':
      if (s !== 'IDLE') return `needs IDLE — cell is ${s}`;
      if (runActive) return `run ${runId} is active`;
      return '';
    case 'retract':
      if (!ENGAGED_STATES.has(s)) return `tool not engaged — cell is ${s}`;
      return '';
    case 'reset':
      if (s !== 'FAULT' && s !== 'ESTOP') return `needs FAULT or ESTOP — cell is ${s}`;
      return '';
    case 'start':
      if (runActive) return `run ${runId ?? ''} is active`.replace('  ', ' ');
      if (s !== 'IDLE') return `needs IDLE — cell is ${s}`;
      return '';
    case 'hold':
      if (!runActive) return 'no active run';
      if (store.runStatus === 'held') return 'run is already held';
      return '';
    case 'resume':
      if (!runActive) return 'no active run';
      if (store.runStatus !== 'held') return 'run is not held';
      if (s === 'FAULT' || s === 'ESTOP') return `cell is ${s}: reset it first`;
      return '';
    case 'stop':
      if (!runActive) return 'no active run';
      return '';
    case 'setpoint':
      if (runActive) return `run ${runId ?? ''} is active: its recipe sets the force`.replace('  ', ' ');
      return '';
    default:
      return '';
  }
}
