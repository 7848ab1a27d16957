/*
 * stsi rt-check: the measuring loop of a cyclictest-like wake-up latency check.
 *
 * Compiled at first use by stsi_hil/rtcheck.py with the system C compiler into a cache
 * directory and called through ctypes, which releases the GIL for the whole call: the loop
 * below runs at C speed in the calling thread with no interpreter involvement. The thread's
 * scheduling policy, CPU affinity, timer slack and the process' memory lock are set by the
 * caller before the call.
 *
 * Semantics (those of cyclictest): deadlines lie on a grid start + k * period on
 * CLOCK_MONOTONIC, k = 1, 2, ...; the thread sleeps with clock_nanosleep(TIMER_ABSTIME) to
 * each deadline and records how late it woke. After a wake-up later than one period, the
 * deadlines already past are skipped (counted, not slept to), so one stall is one sample.
 *
 * rtc_wait_until is the controller's own wait (stsi_hil/run/pacing.py): the same sleep,
 * ending `margin` before the deadline, then a spin on the clock to it, all without the GIL.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <stdint.h>
#include <string.h>
#include <sys/mman.h>
#include <time.h>
#include <unistd.h>

#define RTC_ABI 2
#define RTC_STACK_PREFAULT (64 * 1024)

int rtc_abi(void) { return RTC_ABI; }

/* on: lock all current and future pages of the process; else unlock. 0 or errno. */
int rtc_mlockall(int on) {
    if (on ? mlockall(MCL_CURRENT | MCL_FUTURE) : munlockall()) return errno;
    return 0;
}

static inline int64_t ts_ns(const struct timespec *t) {
    return (int64_t)t->tv_sec * 1000000000LL + t->tv_nsec;
}

static inline struct timespec ns_ts(int64_t ns) {
    struct timespec t = {(time_t)(ns / 1000000000LL), (long)(ns % 1000000000LL)};
    return t;
}

/* Touch every page of a buffer so that no page fault lands inside the measurement. */
static void prefault(void *buf, int64_t bytes) {
    long page = sysconf(_SC_PAGESIZE);
    volatile char *p = (volatile char *)buf;
    if (page <= 0) page = 4096;
    for (int64_t i = 0; i < bytes; i += page) p[i] = 0;
    if (bytes > 0) p[bytes - 1] = 0;
}

static void prefault_stack(void) {
    volatile char stack[RTC_STACK_PREFAULT];
    memset((char *)stack, 0, sizeof stack);
}

/*
 * Measure until `max_wakeups` wake-ups are recorded, the deadline index passes
 * `last_deadline` (0: no limit), or *stop becomes non-zero (checked once per period).
 *
 * deadline_ns[i]  deadline of wake-up i, ns after *start_ns
 * latency_ns[i]   how late wake-up i came, ns (clock_gettime after the sleep - deadline)
 * *start_ns       CLOCK_MONOTONIC at the start, ns (the grid's origin)
 * *skipped        deadlines skipped because they had passed when the thread woke (only
 *                 those up to `last_deadline` when it is set)
 *
 * Returns the number of wake-ups recorded, or -errno if a clock call failed.
 */
int64_t rtc_measure(int64_t period_ns, int64_t max_wakeups, int64_t last_deadline,
                    int64_t *deadline_ns, int64_t *latency_ns, int64_t *start_ns,
                    int64_t *skipped, volatile int32_t *stop) {
    struct timespec now, wake;
    int64_t n = 0, k = 1, t0, next, t;
    int ret;

    prefault_stack();
    prefault(deadline_ns, max_wakeups * (int64_t)sizeof(int64_t));
    prefault(latency_ns, max_wakeups * (int64_t)sizeof(int64_t));
    *skipped = 0;
    if (clock_gettime(CLOCK_MONOTONIC, &now) != 0) return -errno;
    t0 = ts_ns(&now);
    *start_ns = t0;
    while (n < max_wakeups && (last_deadline <= 0 || k <= last_deadline) && !*stop) {
        next = t0 + k * period_ns;
        wake = ns_ts(next);
        do {
            ret = clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &wake, NULL);
        } while (ret == EINTR);
        if (ret != 0) return -ret;
        if (clock_gettime(CLOCK_MONOTONIC, &now) != 0) return -errno;
        t = ts_ns(&now);
        deadline_ns[n] = next - t0;
        latency_ns[n] = t - next;
        n++;
        /* the next deadline is the first one still ahead of us */
        k++;
        while (t0 + k * period_ns <= t) {
            if (last_deadline <= 0 || k <= last_deadline) (*skipped)++;
            k++;
        }
    }
    return n;
}

/*
 * The real-time loop's wait: sleep with clock_nanosleep(TIMER_ABSTIME) to
 * deadline_ns - margin_ns (when that is still ahead), then spin on CLOCK_MONOTONIC to
 * deadline_ns. Called through ctypes, so the GIL is released for the whole wait.
 *
 * *woke_ns  CLOCK_MONOTONIC when the sleep returned (0: no sleep, the moment had passed)
 *
 * Returns CLOCK_MONOTONIC at the end of the wait, ns, or -errno if a clock call failed.
 */
int64_t rtc_wait_until(int64_t deadline_ns, int64_t margin_ns, int64_t *woke_ns) {
    struct timespec now, wake;
    int64_t t;
    int ret;

    if (clock_gettime(CLOCK_MONOTONIC, &now) != 0) return -errno;
    t = ts_ns(&now);
    *woke_ns = 0;
    if (deadline_ns - margin_ns > t) {
        wake = ns_ts(deadline_ns - margin_ns);
        do {
            ret = clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &wake, NULL);
        } while (ret == EINTR);
        if (ret != 0) return -ret;
        if (clock_gettime(CLOCK_MONOTONIC, &now) != 0) return -errno;
        t = ts_ns(&now);
        *woke_ns = t;
    }
    while (t < deadline_ns) {
        if (clock_gettime(CLOCK_MONOTONIC, &now) != 0) return -errno;
        t = ts_ns(&now);
    }
    return t;
}
