# The C types of estimator.py for Cython (an "augmenting" .pxd, as aioesphomeapi writes them):
# estimator.py stays plain, typed Python that mypy checks and CPython runs; setup.py compiles it
# with these declarations (annotation_typing off: the .py's annotations are for mypy only).
# Keep every attribute the .py assigns declared here (a cdef class has no __dict__), and each
# function's locals typed so that the per-sample path touches no Python object but the output.
import cython
from libc.math cimport acos, isfinite, log2, sin, sqrt

cdef double _G0, _DIVERGED_VAR, _HYST
cdef Py_ssize_t _SD, _HMIN, _FDT, _XPRI, _PPRI, _XPOST, _PPOST, _T, _SEQ, _ST, _RS, _RDT, _RZ, _RT, _RSEQ

@cython.locals(i=Py_ssize_t)
cdef void _copy(double[::1] dst, Py_ssize_t d0, double[::1] src, Py_ssize_t s0, Py_ssize_t n) noexcept

@cython.locals(col=Py_ssize_t, piv=Py_ssize_t, i=Py_ssize_t, j=Py_ssize_t, k=Py_ssize_t, t=double, m=double, s=double)
cdef void _solve3(double[::1] b, double[::1] rhs) noexcept


@cython.locals(dt=double, hh=double, ident=bint, a=Py_ssize_t,
               pk=Py_ssize_t, pp=Py_ssize_t, i=Py_ssize_t, j=Py_ssize_t, p0=double, p1=double, p2=double,
               xk=Py_ssize_t, xn=Py_ssize_t, xp=Py_ssize_t, dx0=double, dx1=double, dx2=double, pn=Py_ssize_t,
               gd0=double, gd1=double, gd2=double)
cdef void _rts_step(double[::1] h, Py_ssize_t s, Py_ssize_t nx, double[::1] b, double[::1] ct, double[::1] g) noexcept

cdef class RestDetector:
    cdef public Py_ssize_t window, min_samples
    cdef public double accel, var_bound
    cdef public bint stationary
    cdef Py_ssize_t _need, _n, _i, _quiet
    cdef double[::1] _buf
    cdef double _sx, _sy, _sz, _qx, _qy, _qz

    @cython.locals(buf=double[::1], i=Py_ssize_t)
    cpdef void reset(self)

    @cython.locals(buf=double[::1], j=Py_ssize_t, ox=double, oy=double, oz=double, n=double, mx=double, my=double,
                   mz=double, var=double, v=double, mag=double, scale=double)
    cdef bint _update(self, double x, double y, double z) noexcept


cdef class _Job:
    cdef public double[::1] steps
    cdef public Py_ssize_t alloc, head, length, k, e

    cdef Py_ssize_t at(self, Py_ssize_t i) noexcept


cdef class Estimator:
    cdef public object node, counters, params, timeline
    cdef public bint report_changed
    cdef double[::1] _x, _p, _x_prior, _p_prior, _r, _zero, _cpg, _grav, _m, _bias, _bias_var, _sb, _sc, _sg
    cdef double[::1] _hist, _rec, _pend
    cdef Py_ssize_t _hist_alloc, _hist_head, _hist_len, _hist_max, _window, _rec_len, _rec_head, _pend_len, _pend_head
    cdef Py_ssize_t _smooth_steps
    cdef object _jobs
    cdef double _qc, _zupt_var, _bias_walk2, _period_s, _f_dt
    cdef int _oversample
    cdef bint _smoothing, _has_m, _have_prev, _segment_truncated
    cdef long long _k_prev
    cdef RestDetector _rest

    @cython.locals(x=double[::1], p=double[::1], i=Py_ssize_t, a=Py_ssize_t)
    cdef void _start(self, double pos_var, double vel_var, double a0, double a1, double a2) noexcept

    @cython.locals(x=double[::1], p=double[::1], h=double, dt2=double, dt3=double, dt4=double, dt5=double, qc=double,
                   q00=double, q01=double, q02=double, q11=double, q12=double, q22=double, a=Py_ssize_t, b=Py_ssize_t,
                   c=Py_ssize_t, x0=double, x1=double, x2=double, p00=double, p01=double, p02=double, p10=double,
                   p11=double, p12=double, p20=double, p21=double, p22=double, f00=double, f01=double, f02=double,
                   f10=double, f11=double, f12=double, n00=double, n01=double, n02=double, n10=double, n11=double,
                   n12=double, n20=double, n21=double, n22=double)
    cdef void _predict(self, double dt) noexcept

    @cython.locals(x=double[::1], p=double[::1], a=Py_ssize_t, b=Py_ssize_t, c=Py_ssize_t, row=Py_ssize_t, z=double,
                   r=double, c0=double, c1=double, c2=double, s=double, k0=double, k1=double, k2=double,
                   innovation=double)
    cdef void _update(self, Py_ssize_t comp, double z0, double z1, double z2, double r0, double r1, double r2) noexcept

    @cython.locals(x=double[::1], p=double[::1], total=double, sp=double, worst=double, i=Py_ssize_t, a=Py_ssize_t)
    cdef bint _diverged(self) noexcept

    cdef double _timestep(self, long long k) noexcept

    @cython.locals(bw=double, i=Py_ssize_t)
    cdef void _elapse(self, double dt) noexcept

    cpdef object step_raw(self, long long k, long long seq, double t, double sx, double sy, double sz)

    @cython.locals(n=Py_ssize_t, i=Py_ssize_t, k=cython.longlong, t=double, period=double)
    cpdef tuple step_raw_many(self, double anchor, const long long[:] ks, const long long[:] seqs,
                              const long long[:] xs, const long long[:] ys, const long long[:] zs)

    @cython.locals(n=double, zero=double[::1], cpg=double[::1], grav=double[::1], bias=double[::1], m=double[::1],
                   r=double[::1], rec=double[::1], d0=double, d1=double, d2=double, g0=double, g1=double, g2=double,
                   z0=double, z1=double, z2=double, dt=double, zv=double, stationary=bint, o=Py_ssize_t)
    cdef bint _raw(self, long long k, long long seq, double t, double sx, double sy, double sz, list out) except -1

    @cython.locals(dt=double, zv=double, r=double[::1])
    cpdef object step_position(self, long long k, long long seq, double t, double px, double py, double pz,
                               bint board_rest)

    cdef bint _finish(self, long long seq, double t, bint stationary, list out) except -1

    @cython.locals(dt=double, h=double, q00=double, x=double[::1], p=double[::1], total=double, a=Py_ssize_t,
                   b=Py_ssize_t, c=Py_ssize_t, pred=double, row0=double, row1=double, row2=double, p_pp=double, d=double)
    cpdef double position_chi2(self, long long k, double px, double py, double pz, double r)

    @cython.locals(n=Py_ssize_t, w=Py_ssize_t, first=Py_ssize_t, rec=double[::1], keep=Py_ssize_t, src=Py_ssize_t,
                   r=double[::1], i=Py_ssize_t, o=Py_ssize_t, dt=double)
    cdef void _rewind(self)

    @cython.locals(cap=Py_ssize_t, pend=double[::1], o=Py_ssize_t, bias=double[::1], bias_var=double[::1],
                   r=double[::1], i=Py_ssize_t, gain=double)
    cdef void _learn_bias(self, double z0, double z1, double z2) noexcept

    cdef void _mark_truncated(self)

    @cython.locals(drop=Py_ssize_t, cap=Py_ssize_t, grown=double[::1], i=Py_ssize_t, o=Py_ssize_t, h=double[::1])
    cdef void _hist_push(self, double t, double seq, bint stationary)

    @cython.locals(was_moving=bint, last=Py_ssize_t, fresh=double[::1])
    cdef void _smooth(self, list out, double t, long long seq, bint stationary)

    @cython.locals(job=_Job, m=Py_ssize_t, i=Py_ssize_t, o=Py_ssize_t, steps=double[::1])
    cdef void _advance(self, list out, Py_ssize_t budget)

    cdef void _rts_step(self, double[::1] h, Py_ssize_t s, Py_ssize_t nx) noexcept

    @cython.locals(v0=double, v1=double, v2=double)
    cdef object _emit(self, double[::1] xs, Py_ssize_t xo, double[::1] ps, Py_ssize_t po, double t, long long seq,
                      str kind, bint stationary)


# --- the rest policy's filter arithmetic (its classes are plain Python classes, compiled) ---
@cython.locals(h=double, dt2=double, dt3=double, dt4=double, dt5=double, q00=double, q01=double, q02=double,
               q11=double, q12=double, q22=double, a=Py_ssize_t, b=Py_ssize_t, c=Py_ssize_t, x0=double, x1=double,
               x2=double, p00=double, p01=double, p02=double, p10=double, p11=double, p12=double, p20=double,
               p21=double, p22=double, f00=double, f01=double, f02=double, f10=double, f11=double, f12=double,
               n00=double, n01=double, n02=double, n10=double, n11=double, n12=double, n20=double, n21=double,
               n22=double)
cdef void _kf_predict(double[::1] x, double[::1] p, double qc, double dt) noexcept

@cython.locals(a=Py_ssize_t, b=Py_ssize_t, c=Py_ssize_t, row=Py_ssize_t, z=double, r=double, c0=double, c1=double,
               c2=double, s=double, k0=double, k1=double, k2=double, innovation=double)
cdef void _kf_update(double[::1] x, double[::1] p, Py_ssize_t comp, double z0, double z1, double z2, double r0,
                     double r1, double r2) noexcept

@cython.locals(a=Py_ssize_t, b=Py_ssize_t, c=Py_ssize_t, row=Py_ssize_t, i=Py_ssize_t, o=Py_ssize_t, z=double,
               r=double, c0=double, c1=double, c2=double, s=double, k0=double, k1=double, k2=double, ki=double,
               ci=double, m=double, innovation=double)
cdef void _kf_update_with(double[::1] x, double[::1] p, double[::1] gp, Py_ssize_t comp, double z0, double z1,
                          double z2, double r0, double r1, double r2) noexcept

cdef double _norm3(double a, double b, double c) noexcept

cdef double _clamp(double v, double lo, double hi) noexcept


cdef class Detector:
    cdef public object cfg
    cdef public double gamma, exit_factor, vector_sd, long_floor, learn_weight, max_level, max_spread
    cdef public Py_ssize_t w, w_long, min_run, retract_n, ring_len, filled, run, rest_len
    cdef public double sigma2, g, level0, level, sd_short, sd_long, last_stat, prior_n
    cdef public bint at_rest
    cdef public double[::1] grav
    cdef double[::1] _g0, _ring, _s1, _l1, _c1, _r0, _r1, _rest_sum, _hist
    cdef Py_ssize_t _n, _head, _stat_n, _ds_n, _dl_n, _trail_s, _trail_l
    cdef public Py_ssize_t mem_n
    cdef double _s2, _ds_sum, _dl_sum

    cpdef double gamma_in(self) noexcept

    @cython.locals(t=double)
    cpdef double long_threshold(self) noexcept

    @cython.locals(w=Py_ssize_t, s1=double[::1], g0=double[::1], mx=double, my=double, mz=double, norm=double,
                   scale=double, ex=double, ey=double, ez=double, total=double)
    cpdef double statistic(self) noexcept

    @cython.locals(s=double[::1], g0=double[::1])
    cpdef void window_mean(self, Py_ssize_t length, double[::1] out)

    @cython.locals(n=Py_ssize_t, ring=double[::1], out=double[::1], i=Py_ssize_t, j=Py_ssize_t)
    cdef object _sum_last(self, Py_ssize_t length)

    @cython.locals(m=Py_ssize_t, mean_i=double, sxx=double, bound=double, a=Py_ssize_t, slope=double)
    cpdef bint run_still(self, Py_ssize_t length, double bound_sd)

    @cython.locals(n=Py_ssize_t, w=Py_ssize_t, ring=double[::1], head=Py_ssize_t, g0=double[::1], d0=double,
                   d1=double, d2=double, filled=Py_ssize_t, s1=double[::1], l1=double[::1], c1=double[::1],
                   j=Py_ssize_t, o0=double, o1=double, o2=double, sq=double, i=Py_ssize_t)
    cdef void _push(self, double f0, double f1, double f2)

    @cython.locals(stat=double, i=double, g0=double[::1], d0=double, d1=double, d2=double, r0=double[::1],
                   r1=double[::1])
    cpdef tuple update(self, double f0, double f1, double f2)

    @cython.locals(i=Py_ssize_t)
    cdef void _reset_run(self)

    @cython.locals(g=double[::1], m=double[::1], dev_s=double, long_ok=bint, dev_l=double, thr_s=double,
                   thr_l=double, cap=Py_ssize_t, rs=double[::1], g0=double[::1], k=Py_ssize_t, kn=double,
                   decay=double)
    cdef tuple _at_rest(self, double f0, double f1, double f2, double stat)

    @cython.locals(x=double, i=Py_ssize_t)
    cdef Py_ssize_t _bin(self, double stat)

    @cython.locals(half=double, seen=double, i=Py_ssize_t)
    cdef double _median_stat(self)

    @cython.locals(s=double[::1], g0=double[::1], i=Py_ssize_t)
    cpdef void accept(self, Py_ssize_t run, double prior_n=*)

    @cython.locals(back=Py_ssize_t, n=Py_ssize_t, ring=double[::1], rs=double[::1], i=Py_ssize_t, j=Py_ssize_t,
                   k=Py_ssize_t, g0=double[::1], wt=double, level=double, v=double, top=double, gr=double[::1],
                   gn=double, rms=double, floor=double, kn=double)
    cpdef void end(self, Py_ssize_t count)


cdef class Filter:
    cdef public double qc, f_dt
    cdef public double[::1] x, p, x_prior, p_prior

    cpdef void predict(self, double dt)

    cpdef void update(self, Py_ssize_t comp, double z0, double z1, double z2, double r0, double r1, double r2)

    @cython.locals(x=double[::1], p=double[::1], total=double, sp=double, worst=double, i=Py_ssize_t, a=Py_ssize_t)
    cpdef bint diverged(self)

    cpdef void record(self, double[::1] h, Py_ssize_t o)

    cpdef void anchor(self, double[::1] h, Py_ssize_t o)


# --- the rest policy's classes ---
cdef Py_ssize_t _EV_NONE, _EV_CANDIDATE, _EV_END, _STATE, _FS
cdef Py_ssize_t _QS, _Q_PUSH, _Q_INPUT, _Q_ZUPT, _Q_TAGGED, _Q_STATIONARY
cdef double _DEG, _RAD

cdef object _room(Py_ssize_t n)

cdef void _save_pair(Filter kf, Filter pub, double[::1] buf, Py_ssize_t o)

cdef void _load_pair(Filter kf, Filter pub, double[::1] buf, Py_ssize_t o)

cdef void _filter_pair(Filter kf, Filter pub, double period_s, double[::1] r, double zr, double a0, double a1,
                       double a2, bint zupt)


cdef class _Pass:
    cdef public double[::1] kb, pb
    cdef public Py_ssize_t n, first, seg_start, j0, k, e
    cdef public bint final


cdef class _Rerun:
    cdef public Filter kf, pub
    cdef public Py_ssize_t j, seg_start, j0, end, moving, s, first, base, qcap, nq, iq, q_k
    cdef public double[::1] g_from, g_to, g_new, path, kb, pb, q
    cdef public bint inflated, keep

    cpdef Py_ssize_t left(self)

    @cython.locals(grown=double[::1], o=Py_ssize_t, q=double[::1])
    cdef void put(self, Py_ssize_t k, Py_ssize_t flags, double a0, double a1, double a2)


cdef class Tracker:
    cdef public object node, timeline, cfg, speeds, passes
    cdef public double period_s, zupt_r, prior_n
    cdef public bint smoothing, has_anchor, brisk, has_undo, vel_unknown
    cdef public Detector det
    cdef public Filter kf, pub
    cdef public double[::1] r, g_seg, seg_state, seg_anchor
    cdef public Py_ssize_t history_steps, k, rest_start, seg_start, accepted_at, smooth_steps
    cdef public Py_ssize_t accepted, refused, retracted, truncated
    cdef public list tilts_deg
    cdef public Py_ssize_t rest_n, revise_n, revised
    cdef public object alt  # a _Branch (a plain class) or None
    cdef Py_ssize_t _fcap, _base, _sv_cap, _sv_max, _sv_head, _sv_len, _u_seg_start
    cdef double[::1] _f, _saved, _u_state, _u_anchor, _u_g, _path, _sb, _sc, _sg
    cdef bint _u_has_anchor, _u_brisk, _u_vel_unknown
    cdef public _Rerun rerun
    cdef public Py_ssize_t rerun_steps
    cdef double[::1] _u_live
    cdef list _late

    cdef void _save(self, double[::1] buf, Py_ssize_t o)

    cdef void _load(self, double[::1] buf, Py_ssize_t o)

    cdef void _save_anchor(self)

    @cython.locals(rr=_Rerun)
    cdef void _push_saved(self)
    cdef void _grow_saved(self)

    @cython.locals(cap=Py_ssize_t)
    cdef void _push_state(self, Filter kf, Filter pub)

    @cython.locals(k=Py_ssize_t, cap=Py_ssize_t, grown=double[::1], j=Py_ssize_t, o=Py_ssize_t, f=double[::1])
    cdef void _hold(self, double f0, double f1, double f2, double t, double seq, bint tagged)

    cdef Py_ssize_t _fo(self, Py_ssize_t j) noexcept

    cpdef Py_ssize_t held(self)

    @cython.locals(rr=_Rerun)
    cdef void _filter(self, double a0, double a1, double a2, bint zupt)

    @cython.locals(f=double[::1], o=Py_ssize_t, g=double[::1], x=double[::1])
    cdef void _moving_step(self, Py_ssize_t j)

    @cython.locals(ps=_Pass, out=list)
    cdef list _release(self)

    @cython.locals(n=Py_ssize_t, ps=_Pass)
    cpdef Py_ssize_t pending(self)

    @cython.locals(ps=_Pass, m=Py_ssize_t, i=Py_ssize_t, kb=double[::1], pb=double[::1], o=Py_ssize_t,
                   j=Py_ssize_t, kb_t=double)
    cdef void _advance(self, list out, Py_ssize_t budget)

    @cython.locals(out=list)
    cpdef list rebase(self)

    @cython.locals(out=list)
    cpdef list drain(self)

    @cython.locals(out=list)
    cpdef list skip(self, double dt)

    cpdef bint diverged(self)

    @cython.locals(v0=double, v1=double, v2=double)
    cdef object _emit(self, double[::1] x, Py_ssize_t xo, double[::1] p, Py_ssize_t po, double t, long long seq,
                      str kind, bint stationary)

    @cython.locals(k=Py_ssize_t, keep_from=Py_ssize_t, self_kf=Filter)
    cpdef void step(self, double f0, double f1, double f2, double t, long long seq, bint tagged, list out)

    @cython.locals(det=Detector, event=Py_ssize_t, count=Py_ssize_t, back=Py_ssize_t, first_moving=Py_ssize_t,
                   j=Py_ssize_t, g=double[::1])
    cdef void _decide(self, Py_ssize_t k, double f0, double f1, double f2)

    @cython.locals(det=Detector, j=Py_ssize_t)
    cdef void _retract(self, Py_ssize_t k, Py_ssize_t count)

    @cython.locals(x=double[::1], total=double, a=Py_ssize_t, dg=double, v=double, model=double, var=double)
    cdef double _gate(self, double[::1] v_var, double dg0, double dg1, double dg2, double seg_s, double share_s)

    @cython.locals(v=tuple, va=tuple)
    cdef void _candidate(self, Py_ssize_t k, Py_ssize_t count)

    @cython.locals(det=Detector, kf=Filter, period_s=double, seg_start=Py_ssize_t, g_seg=double[::1], lost=bint,
                   full_count=Py_ssize_t, j0=Py_ssize_t, m=double[::1], dg0=double, dg1=double, dg2=double,
                   seg_len=Py_ssize_t, moving=Py_ssize_t, total=Py_ssize_t, path=double[::1], speeds=double[::1],
                   acc=double, i=Py_ssize_t, last=double, share=double, share_s=double, v_var=double[::1],
                   n_seg=Py_ssize_t, a=Py_ssize_t, pv=double, rv=double, seg_s=double, d2_tilt=double,
                   d2_level=double, tilt_deg=double, tilt_max=double, t2=double, dg_norm=double, tilt_ok=bint,
                   level_ok=bint, still=bint, verdict=Py_ssize_t)
    cdef tuple _verdict(self, Py_ssize_t k, Py_ssize_t count)

    @cython.locals(det=Detector, seg_start=Py_ssize_t, g_seg=double[::1], g_new=double[::1], relevel=bint,
                   g_to=double[::1], dot=double, cos_tilt=double)
    cdef void _accept(self, Py_ssize_t k, Py_ssize_t j0, Py_ssize_t count, bint tilt_ok, bint level_ok, double d2_tilt,
                      double d2_level, bint lost, Py_ssize_t moving, Py_ssize_t verdict)


    @cython.locals(out=list)
    cpdef list settle(self)

    @cython.locals(seg_start=Py_ssize_t, rr=_Rerun, n_steps=Py_ssize_t, kb=double[::1], pb=double[::1], i=Py_ssize_t)
    cdef void _rerun_start(self, Py_ssize_t j0, Py_ssize_t k, Py_ssize_t moving, double[::1] g_to, double[::1] g_new)

    @cython.locals(j=Py_ssize_t, o=Py_ssize_t, kb=double[::1], f=double[::1], q=Py_ssize_t)
    cdef void _rerun_mark(self, _Rerun rr, Py_ssize_t i)

    @cython.locals(rr=_Rerun, q=double[::1], o=Py_ssize_t, flags=cython.longlong)
    cdef void _rerun_hold(self, Py_ssize_t k, double t, long long seq, bint tagged, bint stationary)

    @cython.locals(rr=_Rerun, left=Py_ssize_t, calls=Py_ssize_t, share=Py_ssize_t)
    cdef Py_ssize_t _rerun_budget(self, Py_ssize_t k)

    @cython.locals(rr=_Rerun, kf=Filter, pub=Filter, period_s=double, r=double[::1], zr=double, g_seg=double[::1],
                   g_to=double[::1], path=double[::1], seg_start=Py_ssize_t, f=double[::1], j=Py_ssize_t, w=double,
                   o=Py_ssize_t, seg_len=Py_ssize_t, seg_s=double, u=double[::1], a=Py_ssize_t, e=double,
                   corr=double, g=double[::1], q=double[::1], flags=cython.longlong)
    cdef void _rerun_advance(self, list out, Py_ssize_t budget)

    @cython.locals(rr=_Rerun, i=Py_ssize_t, n=Py_ssize_t, j=Py_ssize_t, q=double[::1], o=Py_ssize_t,
                   flags=cython.longlong)
    cdef void _rerun_retract(self, Py_ssize_t k)

cdef class MotionEstimator:
    cdef public object node, counters, params
    cdef public Tracker tracker
    cdef public bint report_changed
    cdef object _timeline, _cfg
    cdef list _held
    cdef double[::1] _m, _zero, _cpg, _last
    cdef bint _has_m, _have_prev, _have_last
    cdef Py_ssize_t _oversample, _truncated_seen, _reported_a, _reported_r
    cdef double _period_s, _prior_n
    cdef long long _k_prev

    cdef Tracker _tr(self)

    cpdef object step_raw(self, long long k, long long seq, double t, double sx, double sy, double sz)

    @cython.locals(n=double, zero=double[::1], cpg=double[::1], m=double[::1], d0=double, d1=double, d2=double,
                   g0=double, g1=double, g2=double, f0=double, f1=double, f2=double, tr=Tracker, start=Py_ssize_t,
                   period=double, missing=cython.longlong, fill=cython.longlong, last=double[::1], i=cython.longlong)
    cdef bint _raw(self, long long k, long long seq, double t, double sx, double sy, double sz, list out) except -1

    @cython.locals(n=Py_ssize_t, i=Py_ssize_t, k=cython.longlong, period=double)
    cpdef tuple step_raw_many(self, double anchor, const long long[:] ks, const long long[:] seqs,
                              const long long[:] xs, const long long[:] ys, const long long[:] zs)

    @cython.locals(pub=Filter, dt=double, h=double, q00=double, x=double[::1], p=double[::1], total=double,
                   a=Py_ssize_t, b=Py_ssize_t, c=Py_ssize_t, pred=double, row0=double, row1=double, row2=double,
                   p_pp=double, d=double)
    cpdef double position_chi2(self, long long k, double px, double py, double pz, double r)
