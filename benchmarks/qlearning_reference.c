/* Plain C reference for benchmarks/bench_engine.py: epsilon-greedy one-step Q-learning over a
 * deterministic transition table, with the same work per step as the engine's run_episodes
 * (SplitMix64 draws, random tie-breaking argmax, the model record, the Q update).
 * Usage: qlearning_reference TABLE_FILE EPISODES EPSILON SEED
 * TABLE_FILE: "S A start" then S*A lines "next_state reward terminal".
 * SEED: the raw SplitMix64 state; make_rng(seed)[0] in Python gives the engine's, so both
 * draw the same numbers and take the same steps (bench_engine.py checks it).
 * Prints: total_steps seconds */
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

static uint64_t rng_state;

static inline double uniform(void) {
    uint64_t z = (rng_state += 0x9E3779B97F4A7C15ULL);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
    z ^= z >> 31;
    return (double)(z >> 11) * (1.0 / 9007199254740992.0);
}

static inline int uniform_action(int n) {
    int a = (int)(uniform() * n);
    return a < n - 1 ? a : n - 1;
}

static inline int greedy_action(const double *row, int n) {
    double best = row[0];
    int n_best = 1;
    for (int a = 1; a < n; a++) {
        if (row[a] > best) { best = row[a]; n_best = 1; }
        else if (row[a] == best) n_best++;
    }
    int pick = n_best == 1 ? 0 : uniform_action(n_best);
    for (int a = 0; a < n; a++)
        if (row[a] == best && pick-- == 0) return a;
    return 0;
}

#define SLOTS 2

int main(int argc, char **argv) {
    if (argc != 5) { fprintf(stderr, "usage: %s TABLE EPISODES EPSILON SEED\n", argv[0]); return 2; }
    FILE *f = fopen(argv[1], "r");
    int S, A, start;
    if (!f || fscanf(f, "%d %d %d", &S, &A, &start) != 3) { fprintf(stderr, "bad table\n"); return 2; }
    long *next_state = malloc(sizeof(long) * S * A);
    double *reward = malloc(sizeof(double) * S * A);
    char *terminal = malloc(S * A);
    for (int i = 0; i < S * A; i++) {
        int t;
        if (fscanf(f, "%ld %lf %d", &next_state[i], &reward[i], &t) != 3) { fprintf(stderr, "bad table\n"); return 2; }
        terminal[i] = (char)t;
    }
    fclose(f);
    long episodes = atol(argv[2]);
    double epsilon = atof(argv[3]), alpha = 0.01, gamma = 0.95;
    rng_state = strtoull(argv[4], NULL, 10);
    const long max_episode_steps = 10000;
    double *q = calloc(S * A, sizeof(double));
    long *count = calloc(S * A, sizeof(long)), *succ_count = calloc(S * A * SLOTS, sizeof(long));
    double *reward_sum = calloc(S * A, sizeof(double)), *reward_last = calloc(S * A, sizeof(double));
    long *succ = malloc(sizeof(long) * S * A * SLOTS);
    char *succ_terminal = calloc(S * A * SLOTS, 1);
    for (int i = 0; i < S * A * SLOTS; i++) succ[i] = -1;

    struct timespec t0, t1;
    clock_gettime(CLOCK_MONOTONIC, &t0);
    long total = 0;
    for (long e = 0; e < episodes; e++) {
        long s = start;
        for (long t = 0; t < max_episode_steps; t++) {
            int a = uniform() < epsilon ? uniform_action(A) : greedy_action(q + s * A, A);
            long i = s * A + a, s_next = next_state[i];
            char done = terminal[i];
            double r = reward[i];
            int k = 0; /* the model record */
            for (; k < SLOTS; k++) {
                long occupant = succ[i * SLOTS + k];
                if (occupant == s_next && succ_terminal[i * SLOTS + k] == done) break;
                if (occupant == -1) { succ[i * SLOTS + k] = s_next; succ_terminal[i * SLOTS + k] = done; break; }
            }
            if (k == SLOTS) { fprintf(stderr, "slots full\n"); return 1; }
            count[i]++; reward_sum[i] += r; reward_last[i] = r; succ_count[i * SLOTS + k]++;
            double target = r;
            if (!done) {
                const double *row = q + s_next * A;
                double m = row[0];
                for (int b = 1; b < A; b++) if (row[b] > m) m = row[b];
                target += gamma * m;
            }
            q[i] += alpha * (target - q[i]);
            total++;
            s = s_next;
            if (done) break;
        }
    }
    clock_gettime(CLOCK_MONOTONIC, &t1);
    printf("%ld %.9f\n", total, (t1.tv_sec - t0.tv_sec) + 1e-9 * (t1.tv_nsec - t0.tv_nsec));
    return 0;
}
