// Audit trail (engineers and admins): who changed what, when, from where, the outcome and the
// old → new values. Filters (user, action, outcome, time window), paged, newest first.
// Read-only, like the API (GET /api/v1/audit). Other roles get the reason instead of data.

import { get, listItems, listTotal } from '../api.js';
import { h, fill, fmtDateTime, fmtForce, localInputToIso, parseTime } from '../ui.js';
import { roleGate } from '../store.js';

export const AUDIT_ROLE = 'engineer'; // server/routers/audit.py: dependencies=[Engineer]
const PAGE = 25;
const OUTCOMES = ['ok', 'denied', 'rejected', 'rate_limited', 'error'];
// The actions handlers name (server/audit.py callers); "x.*" is a prefix filter.
const ACTIONS = [
  ['setpoint', 'Setpoint'],
  ['controller', 'Controller gains'],
  ['control.*', 'Cell control, E-STOP'],
  ['run.*', 'Runs'],
  ['recipe.*', 'Recipes'],
  ['alarm.*', 'Alarm acks'],
  ['auth.*', 'Sign-in / out'],
  ['user.*', 'Users'],
  ['token.*', 'API tokens'],
  ['sim.*', 'Simulator faults'],
];
// Values shown with their unit, per action.
const FORMATTERS = { setpoint: (v) => (typeof v === 'number' ? `${fmtForce(v)} N` : null) };

export function mount(root, params) {
  const why = roleGate(AUDIT_ROLE);
  if (why) return denied(root, why);
  return list(root, params.query);
}

// ------------------------------------------------------------------ not allowed
function denied(root, why) {
  root.append(
    h('div', { class: 'page-head' }, h('h1', {}, 'Audit trail')),
    h('div', { class: 'card audit-denied', testid: 'audit-denied', role: 'alert' },
      h('div', { class: 'audit-denied-title' }, 'Not available for your role'),
      h('div', { class: 'gate-reason audit-denied-reason', testid: 'audit-denied-reason' }, `The audit trail ${why}.`),
      h('div', { class: 'muted' }, 'Ask an engineer or an admin to sign in on this panel to review who changed what.'),
      h('a', { class: 'btn', href: '#/live' }, '‹ Back to Live')));
  return {};
}

// ------------------------------------------------------------------ list
function list(root, q) {
  const offset = Math.max(0, +(q.get('offset') || 0));

  const user = h('input', { type: 'text', testid: 'audit-filter-user', placeholder: 'user name or token:<name>', value: q.get('user') || '', autocomplete: 'off', autocapitalize: 'off', spellcheck: 'false' });
  const actionSel = h('select', { testid: 'audit-filter-action' }, h('option', { value: '' }, 'Any action'),
    ACTIONS.map(([v, label]) => h('option', { value: v }, label)));
  const wanted = q.get('action') || '';
  if (wanted && !ACTIONS.some(([v]) => v === wanted)) actionSel.append(h('option', { value: wanted }, wanted));
  actionSel.value = wanted;
  const outcomeSel = h('select', { testid: 'audit-filter-outcome' }, h('option', { value: '' }, 'Any outcome'),
    OUTCOMES.map((o) => h('option', { value: o }, outcomeLabel(o))));
  outcomeSel.value = q.get('outcome') || '';
  const from = h('input', { type: 'datetime-local', step: 1, testid: 'audit-filter-from', value: q.get('from') || '' });
  const to = h('input', { type: 'datetime-local', step: 1, testid: 'audit-filter-to', value: q.get('to') || '' });
  const apply = h('button', { type: 'button', class: 'primary', testid: 'audit-filter-apply' }, 'Apply');
  const reset = h('a', { class: 'btn', href: '#/audit', testid: 'audit-filter-reset' }, 'Clear');

  const go = (extra = {}) => {
    const p = new URLSearchParams();
    if (user.value.trim()) p.set('user', user.value.trim());
    if (actionSel.value) p.set('action', actionSel.value);
    if (outcomeSel.value) p.set('outcome', outcomeSel.value);
    if (from.value) p.set('from', from.value);
    if (to.value) p.set('to', to.value);
    for (const [k, v] of Object.entries(extra)) if (v) p.set(k, v);
    const s = p.toString();
    location.hash = `#/audit${s ? '?' + s : ''}`;
  };
  apply.addEventListener('click', () => go());
  user.addEventListener('keydown', (e) => { if (e.key === 'Enter') go(); });
  actionSel.addEventListener('change', () => go());
  outcomeSel.addEventListener('change', () => go());

  const count = h('span', { class: 'muted audit-count', testid: 'audit-count' });
  const err = h('div', { class: 'form-error', hidden: true, testid: 'audit-error' });
  const body = h('div', { class: 'card audit-card', testid: 'audit-table' }, h('div', { class: 'empty' }, 'Loading…'));
  const pager = h('div', { class: 'pager', testid: 'audit-pager' });
  root.append(
    h('div', { class: 'page-head' }, h('h1', {}, 'Audit trail'), h('span', { class: 'muted' }, 'every change and sign-in, newest first'),
      h('span', { class: 'spacer' }), count),
    h('div', { class: 'card filters audit-filters', testid: 'audit-filters' },
      h('label', { class: 'field' }, 'User', user),
      h('label', { class: 'field' }, 'Action', actionSel),
      h('label', { class: 'field' }, 'Outcome', outcomeSel),
      h('label', { class: 'field' }, 'From', from),
      h('label', { class: 'field' }, 'To', to),
      h('div', { class: 'btn-pair' }, apply, reset)),
    err, body, pager);

  async function load() {
    try {
      const resp = await get('audit', {
        user: q.get('user'), action: q.get('action'), outcome: q.get('outcome'),
        since: localInputToIso(q.get('from')), until: localInputToIso(q.get('to')),
        limit: PAGE, offset,
      });
      const items = listItems(resp);
      const total = listTotal(resp);
      count.textContent = total !== null ? `${total} entr${total === 1 ? 'y' : 'ies'}` : '';
      if (!items.length) {
        fill(body, h('div', { class: 'empty', testid: 'audit-empty' }, 'No audit entries match these filters.'));
        pager.replaceChildren();
        return;
      }
      fill(body, table(items));
      fill(pager,
        h('button', { type: 'button', class: 'small', testid: 'audit-newer', disabled: offset === 0, onclick: () => go({ offset: String(Math.max(0, offset - PAGE)) }) }, '‹ Newer'),
        h('span', { class: 'muted', testid: 'audit-range' }, `${offset + 1}–${offset + items.length}${total !== null ? ` of ${total}` : ''}`),
        h('button', { type: 'button', class: 'small', testid: 'audit-older', disabled: total !== null ? offset + items.length >= total : items.length < PAGE, onclick: () => go({ offset: String(offset + PAGE) }) }, 'Older ›'));
    } catch (e) {
      body.replaceChildren();
      err.textContent = `Could not load the audit trail: ${e.message}`;
      err.hidden = false;
    }
  }

  load();
  return {};
}

function table(items) {
  return h('table', { class: 'list audit' },
    h('thead', {}, h('tr', {}, ['Time', 'Who', 'Action', 'Outcome', 'Change'].map((t) => h('th', {}, t)))),
    h('tbody', {}, items.map(row)));
}

function row(e) {
  const t = parseTime(e.time);
  return h('tr', {
    class: `audit-row outcome-${e.outcome}`, testid: 'audit-row',
    dataset: { id: String(e.id), actor: e.actor || '', action: e.action, outcome: e.outcome, time: t ? t.toISOString() : '' },
  },
  h('td', { class: 'times', title: t ? t.toISOString() : '' }, fmtDateTime(e.time)),
  h('td', { class: 'audit-who', testid: 'audit-who' },
    h('b', {}, e.actor || 'anonymous'),
    h('div', { class: 'audit-sub' },
      e.actor_role ? h('span', { class: 'chip role', testid: 'audit-role' }, e.actor_role) : null,
      h('span', {}, [e.auth, e.client_addr ? `from ${e.client_addr}` : null].filter(Boolean).join(' · ')))),
  h('td', { class: 'audit-action' },
    h('b', { class: 'audit-action-name', testid: 'audit-action' }, e.action),
    h('div', { class: 'audit-sub num' }, `${e.method} ${e.path}`)),
  h('td', {},
    h('span', { class: `chip ${e.outcome}`, testid: 'audit-outcome' }, outcomeLabel(e.outcome)),
    e.status_code ? h('div', { class: 'audit-sub num' }, `HTTP ${e.status_code}`) : null),
  h('td', { class: `audit-change ${e.outcome === 'ok' ? '' : 'refused'}`, testid: 'audit-change' },
    changeLines(e.detail, e.action),
    e.outcome === 'ok' ? null : h('div', { class: 'chg-note' }, 'refused: nothing was changed')));
}

function outcomeLabel(o) { return String(o).replace(/_/g, ' '); }

// ------------------------------------------------------------------ old → new, readably
/** One line per changed value ("key: old → new"), then the other details ("key: value"). */
function changeLines(detail, action) {
  if (!detail || typeof detail !== 'object' || !Object.keys(detail).length) return h('span', { class: 'muted' }, '—');
  const lines = [];
  const hasOld = 'old' in detail, hasNew = 'new' in detail;
  if (hasOld || hasNew) {
    const { old, new: nu } = detail;
    if (!isObj(old) && !isObj(nu)) {
      lines.push(changeLine(null, hasOld ? old : undefined, hasNew ? nu : undefined, action));
    } else {
      const fo = isObj(old) ? flatten(old) : {}, fn = isObj(nu) ? flatten(nu) : {};
      for (const k of new Set([...Object.keys(fo), ...Object.keys(fn)])) {
        if (hasOld && hasNew && JSON.stringify(fo[k]) === JSON.stringify(fn[k])) continue; // unchanged
        lines.push(changeLine(k, hasOld ? fo[k] : undefined, hasNew ? fn[k] : undefined, action));
      }
    }
  }
  for (const [k, v] of Object.entries(detail)) {
    if (k === 'old' || k === 'new' || v === null || v === undefined || v === '') continue;
    lines.push(h('div', { class: 'chg' }, h('span', { class: 'chg-key' }, `${keyLabel(k)}:`), ' ', h('span', {}, value(v, action))));
  }
  return lines.length ? lines : h('span', { class: 'muted' }, 'no change');
}

function changeLine(key, old, nu, action) {
  return h('div', { class: 'chg', testid: 'audit-diff' },
    key ? h('span', { class: 'chg-key' }, `${keyLabel(key)}:`) : null, key ? ' ' : null,
    old !== undefined ? h('span', { class: 'chg-old', testid: 'audit-old' }, value(old, action)) : null,
    old !== undefined && nu !== undefined ? h('span', { class: 'chg-arrow', 'aria-label': 'changed to' }, ' → ') : null,
    nu !== undefined ? h('span', { class: 'chg-new', testid: 'audit-new' }, value(nu, action)) : null);
}

function value(v, action) {
  const special = FORMATTERS[action]?.(v);
  if (special) return special;
  if (v === null || v === undefined) return '—';
  if (typeof v === 'number') return Number.isInteger(v) ? String(v) : String(+v.toFixed(4));
  if (typeof v === 'boolean') return v ? 'yes' : 'no';
  if (Array.isArray(v)) return v.map((x) => value(x)).join(', ') || '—';
  if (isObj(v)) return Object.entries(flatten(v)).map(([k, x]) => `${keyLabel(k)} ${value(x)}`).join(', ');
  return String(v);
}

const isObj = (v) => v !== null && typeof v === 'object' && !Array.isArray(v);

function flatten(obj, prefix = '', out = {}) {
  for (const [k, v] of Object.entries(obj)) {
    if (isObj(v)) flatten(v, `${prefix}${k}.`, out);
    else out[`${prefix}${k}`] = v;
  }
  return out;
}

function keyLabel(k) { return k.replace(/_/g, ' '); }
