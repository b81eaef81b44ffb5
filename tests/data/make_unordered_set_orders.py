"""How tests/data/unordered_set_orders.json was made: random insert/erase sequences on
`std::unordered_set<int>`, run by g++'s libstdc++ (the library EvoGym's C++ is built with), and the
iteration order (with the bucket count) after each sequence, for `misco_jax.sim.bvh.StdUnorderedSet`.

    python tests/data/make_unordered_set_orders.py      # needs g++ (development only)
"""

import json
import os
import random
import subprocess
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
HARNESS = r"""
#include <iostream>
#include <string>
#include <unordered_set>
int main() {
    std::unordered_set<int> s;
    std::string op;
    int k;
    while (std::cin >> op) {
        if (op == "i") { std::cin >> k; s.insert(k); }
        else if (op == "e") { std::cin >> k; s.erase(k); }
        else if (op == "p") {
            std::cout << s.bucket_count();
            for (int x : s) std::cout << " " << x;
            std::cout << "\n";
            s.clear();
            s = std::unordered_set<int>();
        }
    }
}
"""


def main() -> None:
    rng = random.Random(0)
    cases = []
    for _ in range(80):
        keys = rng.choice([12, 40, 200, 3000])
        ops = [("i" if rng.random() < 0.7 else "e", rng.randrange(keys)) for _ in range(rng.choice([6, 30, 150, 400]))]
        cases.append(ops)
    with tempfile.TemporaryDirectory() as tmp:
        src, exe = os.path.join(tmp, "h.cpp"), os.path.join(tmp, "h")
        open(src, "w").write(HARNESS)
        subprocess.run(["g++", "-O1", "-o", exe, src], check=True)
        text = "".join("".join(f"{o} {k}\n" for o, k in ops) + "p\n" for ops in cases)
        out = subprocess.run([exe], input=text, capture_output=True, text=True, check=True).stdout.splitlines()
    version = subprocess.run(["g++", "--version"], capture_output=True, text=True).stdout.splitlines()[0]
    data = {
        "compiler": version,
        "cases": [
            {"ops": ops, "bucket_count": int(line.split()[0]), "order": [int(x) for x in line.split()[1:]]}
            for ops, line in zip(cases, out)
        ],
    }
    tmp_path = os.path.join(HERE, "unordered_set_orders.json.tmp")
    with open(tmp_path, "w") as f:
        json.dump(data, f, separators=(",", ":"))
    os.replace(tmp_path, os.path.join(HERE, "unordered_set_orders.json"))


if __name__ == "__main__":
    main()
