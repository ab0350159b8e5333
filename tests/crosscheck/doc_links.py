"""Checks the relative links of README.md, BENCHMARKS.md and docs/**/*.md: every target file must exist,
and every #anchor must be an `<a id>` or a heading of the target. Also checks that every
`docs/bench/data/...` path named in backticks or in a command block exists (bar placeholders and
files directly in docs/bench/data/, where the scripts write a new run). From the repository root:

    python3 tests/crosscheck/doc_links.py      (run by `make test`)
"""
import glob
import os
import re
import sys

LINK = re.compile(r'!?\[[^\]]*\]\(([^)\s]+)\)')
CODE_PATH = re.compile(r'`(docs/bench/data/[^`{}*<\s]+)`')
BLOCK_PATH = re.compile(r'(docs/bench/data/[^`{}*<\s),;]+)')


def slug(heading):
    s = heading.strip().lower()
    s = re.sub(r'[^\w\- ]', '', s)
    return s.replace(' ', '-')


def anchors(path):
    text = open(path, encoding='utf-8').read()
    ids = set(re.findall(r'<a id="([^"]+)"></a>', text))
    for line in text.split('\n'):
        m = re.match(r'#+ (.*)', line)
        if m:
            ids.add(slug(m.group(1)))
    return ids


def main():
    files = ['README.md', 'BENCHMARKS.md'] + sorted(glob.glob('docs/**/*.md', recursive=True))
    bad, n = [], 0
    for f in files:
        text = open(f, encoding='utf-8').read()
        in_code = False
        for i, line in enumerate(text.split('\n'), 1):
            if line.startswith('```'):
                in_code = not in_code
                continue
            if in_code:   # commands: the data paths they name must exist (placeholders aside)
                for p in BLOCK_PATH.findall(line):
                    n += 1
                    new_run = os.path.dirname(p) == 'docs/bench/data'   # where scripts write new runs
                    if not new_run and not p.endswith('_tT.json') and not os.path.exists(p.rstrip('/')):
                        bad.append(f'{f}:{i}: {p}: no such file')
                continue
            for target in LINK.findall(line):
                if re.match(r'[a-z]+:', target):
                    continue
                n += 1
                path, _, anchor = target.partition('#')
                full = os.path.normpath(os.path.join(os.path.dirname(f), path)) if path else f
                if not os.path.exists(full):
                    bad.append(f'{f}:{i}: {target}: no such file')
                elif anchor and (not full.endswith('.md') or anchor not in anchors(full)):
                    bad.append(f'{f}:{i}: {target}: no such anchor')
            for p in CODE_PATH.findall(line):
                n += 1
                if os.path.dirname(p) != 'docs/bench/data' and not os.path.exists(p.rstrip('/')):
                    bad.append(f'{f}:{i}: `{p}`: no such file')
    print(f'{n} links and paths checked in {len(files)} files, {len(bad)} broken')
    for b in bad:
        print(b)
    return 1 if bad else 0


if __name__ == '__main__':
    sys.exit(main())
