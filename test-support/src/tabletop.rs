//! The AmbRes text dialogue on 50 tabletop tasks, as the SmolLM2 tests and the candle–llama.cpp parity
//! bench run it: the scene is named in the first message (text-only models see no image), turn 1 asks for
//! the task's objects and turn 2 whether the task is ambiguous, both constrained by the AmbRes schemas.

use ambres_core::model::{ChatRequest, Message};
use ambres_core::outputs::{AmbiguityVerdict, SchemaOutput, TaskObjects};
use ambres_core::prompts;

/// Five tables (three objects each) × ten task templates: 50 `(scene, task)` pairs, the scene as a
/// comma-separated object list. Some tasks are ambiguous (two blocks, "the block"), some are not.
pub fn tasks() -> Vec<(String, String)> {
    let objects = [
        ("red block", "blue block", "green bowl"),
        ("yellow cube", "yellow bowl", "red bowl"),
        ("purple block", "pink block", "gray bowl"),
        ("cyan bowl", "orange block", "brown block"),
        ("green block", "green bowl", "blue bowl"),
    ];
    let templates = [
        "Put the {a} in the {c}.",
        "Pick up the {b}.",
        "Stack the {a} on the {b}.",
        "Move the block into the {c}.",
        "Put the {b} near the bowl.",
        "Bring me the {a}.",
        "Place the block next to the {c}.",
        "Grasp the {b}.",
        "Put some blocks in the {c}.",
        "Put the {a} on the left of the {b}.",
    ];
    let mut tasks = Vec::new();
    for (a, b, c) in objects {
        for template in templates {
            let task = template
                .replace("{a}", a)
                .replace("{b}", b)
                .replace("{c}", c);
            tasks.push((format!("{a}, {b}, {c}"), task));
        }
    }
    tasks
}

/// The first user message: `Objects on the table: {scene}.` and the task as the roles phrase it.
pub fn first_message(scene: &str, task: &str) -> Message {
    Message::user(format!(
        "Objects on the table: {scene}.\n{}",
        prompts::task_text(task)
    ))
}

/// Turn 1 on `messages` (ending with [`first_message`]): the task-objects schema, at most 48 tokens.
pub fn turn1(messages: Vec<Message>) -> ChatRequest {
    ChatRequest::new(messages)
        .with_constraint(TaskObjects::constraint())
        .with_max_tokens(48)
}

/// Turn 2 after turn 1 answered `reply` on `messages`: the reply and the ambiguity question appended,
/// the ambiguity schema, at most 192 tokens.
pub fn turn2(mut messages: Vec<Message>, reply: &str) -> ChatRequest {
    messages.push(Message::assistant(reply));
    messages.push(prompts::ambiguity_turn());
    ChatRequest::new(messages)
        .with_constraint(AmbiguityVerdict::constraint())
        .with_max_tokens(192)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fifty_distinct_tasks_and_the_two_turns() {
        let all = tasks();
        assert_eq!(all.len(), 50);
        let mut distinct: Vec<_> = all.clone();
        distinct.sort();
        distinct.dedup();
        assert_eq!(distinct.len(), 50, "no task repeats");
        let (scene, task) = &all[0];
        assert_eq!(scene, "red block, blue block, green bowl");
        assert_eq!(task, "Put the red block in the green bowl.");
        let first = vec![first_message(scene, task)];
        let one = turn1(first.clone());
        assert_eq!(one.max_tokens(), 48);
        assert_eq!(one.constraint(), Some(&TaskObjects::constraint()));
        assert_eq!(
            one.messages()[0].joined_text(),
            "Objects on the table: red block, blue block, green bowl.\n\
             TASK DESCRIPTION: Put the red block in the green bowl."
        );
        let reply = r#"{"task_objects":["red block","green bowl"]}"#;
        let two = turn2(first, reply);
        let texts: Vec<String> = two.messages().iter().map(Message::joined_text).collect();
        assert_eq!(texts.len(), 3);
        assert_eq!(texts[1], reply);
        assert_eq!(texts[2], prompts::ambiguity_turn().joined_text());
        assert_eq!(two.max_tokens(), 192);
        assert_eq!(two.constraint(), Some(&AmbiguityVerdict::constraint()));
    }
}
