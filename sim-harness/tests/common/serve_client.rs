//! A test client of `sim-harness serve --stdio` (PROTOCOL.md): frames over the built binary's stdin/stdout.
//! Included with `#[path]` by the test files that talk to a server.

use std::io::{Read, Write};
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};
use std::time::{Duration, Instant};

use sim_harness::serve::{Request, Response};

pub struct Client {
    child: Child,
    stdin: Option<ChildStdin>,
    stdout: ChildStdout,
}

impl Client {
    /// `sim-harness serve --stdio` with these further arguments.
    pub fn spawn(args: &[&str]) -> Self {
        let mut child = Command::new(env!("CARGO_BIN_EXE_sim-harness"))
            .args(["serve", "--stdio"])
            .args(args)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("sim-harness runs");
        let stdin = child.stdin.take();
        let stdout = child.stdout.take().expect("stdout piped");
        Self { child, stdin, stdout }
    }

    pub fn send_raw(&mut self, bytes: &[u8]) {
        let stdin = self.stdin.as_mut().expect("stdin open");
        stdin.write_all(bytes).expect("server reads");
        stdin.flush().unwrap();
    }

    pub fn send_frame(&mut self, payload: &[u8]) {
        let mut bytes = (payload.len() as u32).to_le_bytes().to_vec();
        bytes.extend_from_slice(payload);
        self.send_raw(&bytes);
    }

    pub fn send(&mut self, request: &Request) {
        self.send_frame(&postcard::to_stdvec(request).unwrap());
    }

    pub fn receive(&mut self) -> Response {
        let mut len = [0u8; 4];
        self.stdout.read_exact(&mut len).expect("a response frame");
        let mut frame = vec![0u8; u32::from_le_bytes(len) as usize];
        self.stdout.read_exact(&mut frame).expect("the whole frame");
        let (response, rest) = postcard::take_from_bytes::<Response>(&frame).expect("a valid response");
        assert!(rest.is_empty(), "trailing bytes in a response");
        response
    }

    pub fn call(&mut self, request: &Request) -> Response {
        self.send(request);
        self.receive()
    }

    /// Waits for the server to exit (at most 20 s) and returns its exit code.
    pub fn wait(mut self) -> Option<i32> {
        drop(self.stdin.take());
        let deadline = Instant::now() + Duration::from_secs(20);
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                return status.code();
            }
            if Instant::now() > deadline {
                let _ = self.child.kill();
                panic!("the server did not exit");
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}
