/*
 * LD_PRELOAD shim for Debian 12's linux.uml (6.1) on hosts with AVX-512/AMX.
 *
 * UML saves and restores its processes' FPU state with
 * ptrace(PTRACE_{GET,SET}REGSET, NT_X86_XSTATE) using a fixed 832-byte buffer
 * (legacy area + header + YMM).  The host kernel accepts a short GETREGSET but
 * refuses a SETREGSET that is not exactly the host's full XSAVE size
 * (arch/x86/kernel/fpu/regset.c: "count != fpu_user_cfg.max_size" -> EFAULT),
 * so on such hosts (2696+ bytes) UML's first context switch fails with
 * "userspace - ptrace set fp regs failed, errno = 14" and init dies.
 *
 * This shim keeps, per UML save area (the buffer address UML passes), the
 * host's full-size state: a short GETREGSET reads the full state into the side
 * buffer and hands UML its prefix; a short SETREGSET overlays UML's (possibly
 * modified) prefix on that side buffer and writes the full size.  So no
 * register state is lost or mixed between guest threads.  Every other ptrace
 * call goes to glibc unchanged, and on hosts whose XSAVE size matches UML's
 * every call passes straight through.  Built at run time by
 * tests/harness/run_vcan.py and tests/harness/uml_systemd.py.
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <errno.h>
#include <pthread.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <sys/ptrace.h>
#include <sys/types.h>
#include <sys/uio.h>

#ifndef NT_X86_XSTATE
#define NT_X86_XSTATE 0x202
#endif
#define PROBE_SIZE (64 * 1024)
#define SLOTS 8192

typedef long (*ptrace_fn)(int, pid_t, void *, void *);

static ptrace_fn real_ptrace;
static size_t full_size;
static pthread_mutex_t lock = PTHREAD_MUTEX_INITIALIZER;
static struct slot { void *key; unsigned char *buf; } slots[SLOTS];

static ptrace_fn get_real(void)
{
	if (!real_ptrace)
		real_ptrace = (ptrace_fn)dlsym(RTLD_NEXT, "ptrace");
	return real_ptrace;
}

/* The host's full XSAVE size for NT_X86_XSTATE: the kernel shortens iov_len to it. */
static size_t host_size(pid_t pid)
{
	if (!full_size) {
		void *probe = calloc(1, PROBE_SIZE);
		struct iovec iov = { probe, PROBE_SIZE };
		if (probe && get_real()(PTRACE_GETREGSET, pid, (void *)NT_X86_XSTATE, &iov) == 0)
			full_size = iov.iov_len;
		free(probe);
	}
	return full_size;
}

static unsigned char *side_buffer(void *key, int create)
{
	size_t h = ((uintptr_t)key >> 4) % SLOTS;
	for (size_t i = 0; i < SLOTS; i++) {
		struct slot *s = &slots[(h + i) % SLOTS];
		if (s->key == key)
			return s->buf;
		if (!s->key) {
			if (!create)
				return NULL;
			s->buf = calloc(1, full_size);
			if (!s->buf)
				return NULL;
			s->key = key;
			return s->buf;
		}
	}
	return NULL;
}

long ptrace(enum __ptrace_request request, ...)
{
	va_list ap;
	va_start(ap, request);
	pid_t pid = va_arg(ap, pid_t);
	void *addr = va_arg(ap, void *);
	void *data = va_arg(ap, void *);
	va_end(ap);

	ptrace_fn real = get_real();
	if ((request != PTRACE_GETREGSET && request != PTRACE_SETREGSET) || (uintptr_t)addr != NT_X86_XSTATE || !data)
		return real(request, pid, addr, data);

	struct iovec *iov = data;
	size_t size = host_size(pid);
	if (!size || iov->iov_len >= size)
		return real(request, pid, addr, data);

	long rc;
	pthread_mutex_lock(&lock);
	unsigned char *full = side_buffer(iov->iov_base, 1);
	unsigned char *tmp = NULL;
	if (!full) /* table full: a temporary buffer, state of the live task */
		full = tmp = calloc(1, size);
	struct iovec fiov = { full, size };
	if (request == PTRACE_GETREGSET) {
		rc = real(PTRACE_GETREGSET, pid, addr, &fiov);
		if (rc == 0)
			memcpy(iov->iov_base, full, iov->iov_len);
	} else {
		if (tmp) { /* no saved full state: start from the task's live state */
			rc = real(PTRACE_GETREGSET, pid, addr, &fiov);
			if (rc != 0)
				goto out;
		}
		memcpy(full, iov->iov_base, iov->iov_len);
		fiov.iov_len = size;
		rc = real(PTRACE_SETREGSET, pid, addr, &fiov);
	}
out:
	free(tmp);
	pthread_mutex_unlock(&lock);
	return rc;
}
