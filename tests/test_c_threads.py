"""Reentrancy for real: two threads call hc_policy_act at once, with different observations,
under ThreadSanitizer, and every result equals the one-thread result bit for bit."""

import subprocess

import numpy as np

from hcexport.commands.compile import compile_file

from factories import random_checkpoint, random_observations

PROGRAM = r"""
#define _POSIX_C_SOURCE 200809L
#define HC_POLICY_IMPLEMENTATION
#include "hc_policy.h"
#include <pthread.h>
#include <stdio.h>
#include <string.h>

#define N 4000
static float obs[N][HC_POLICY_OBS_DIM];
static float serial[N][HC_POLICY_ACT_DIM], threaded[N][HC_POLICY_ACT_DIM];
static int serial_k[N], threaded_k[N];

typedef struct { int start, step; } job;

static void *worker(void *arg) {
    const job *j = (const job *)arg;
    int r, i;
    for (r = 0; r < 20; ++r)  /* many rounds so the two threads overlap for a long time */
        for (i = j->start; i < N; i += j->step)
            threaded_k[i] = hc_policy_act(obs[i], threaded[i]);
    return NULL;
}

int main(int argc, char **argv) {
    FILE *f = fopen(argv[1], "rb");
    pthread_t t[2];
    job jobs[2] = {{0, 2}, {1, 2}};
    int i, bad = 0;
    (void)argc;
    if (!f || fread(obs, sizeof obs, 1, f) != 1) return 2;
    fclose(f);
    for (i = 0; i < N; ++i) serial_k[i] = hc_policy_act(obs[i], serial[i]);
    for (i = 0; i < 2; ++i) pthread_create(&t[i], NULL, worker, &jobs[i]);
    for (i = 0; i < 2; ++i) pthread_join(t[i], NULL);
    for (i = 0; i < N; ++i)
        if (serial_k[i] != threaded_k[i] || memcmp(serial[i], threaded[i], sizeof serial[i])) ++bad;
    printf("%d mismatches\n", bad);
    return bad != 0;
}
"""


def run_threads(tmp_path, plant_shared_scratch=False):
    model = random_checkpoint(tmp_path / "m.pt", obs_dim=17, act_dim=6, num_subpolicies=8, gate_hidden=(64, 64))
    compile_file(model, tmp_path / "art")
    if plant_shared_scratch:  # the fault: one static scratch shared by every call
        header = tmp_path / "art" / "hc_policy.h"
        text = header.read_text()
        marker = "int hc_policy_act(const float *obs, float *action)\n{\n    float scratch[2][HC_POLICY_MAX_WIDTH];"
        assert marker in text
        header.write_text(text.replace(marker, marker.replace("    float scratch", "    static float scratch")))
    obs = random_observations(17, 4000)
    obs[7, 3] = np.nan  # an error path runs concurrently too
    (tmp_path / "obs.bin").write_bytes(obs.tobytes())
    (tmp_path / "main.c").write_text(PROGRAM)
    exe = tmp_path / "threads"
    subprocess.run(["clang", "-std=c99", "-O1", "-g", "-fsanitize=thread", "-I", str(tmp_path / "art"),
                    str(tmp_path / "main.c"), "-o", str(exe), "-lm", "-lpthread"], check=True, timeout=120)
    return subprocess.run([str(exe), str(tmp_path / "obs.bin")], capture_output=True, text=True, timeout=120,
                          env={"TSAN_OPTIONS": "halt_on_error=1"})


def test_two_threads_at_once_give_the_single_thread_bits(tmp_path):
    r = run_threads(tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.strip() == "0 mismatches" and "ThreadSanitizer" not in r.stderr


def test_a_planted_shared_scratch_is_caught(tmp_path):
    r = run_threads(tmp_path, plant_shared_scratch=True)
    assert r.returncode != 0 and "data race" in r.stderr
